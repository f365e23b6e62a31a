"""Repository-wide pytest set-up."""
import importlib.util


def _installed(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ValueError:  # a module entry without a spec
        return False


# The [hf] extra's doctests need transformers; without it, skip that module's
# doctests (its tests in tests/modules/test_encoders.py skip themselves).
collect_ignore = [] if _installed("transformers") else ["aed_rl/modules/hf_vision.py"]
# The legacy generators run at an old commit (their docstrings), not as doctest modules of today's.
collect_ignore_glob = ["tests/trainers/legacy/make_legacy_*.py"]
# The test folders' conftest.py files are plugins, not doctest modules: --doctest-modules would import
# them a second time as top-level ``conftest`` and fail when two test folders are named on the command line.
collect_ignore_glob += ["tests/conftest.py", "tests/*/conftest.py"]
