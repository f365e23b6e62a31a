"""Issue 18's catalogue (tests/fault_catalogue): every fault and bad-input case must end ``clear`` — a one-line
refusal naming the file, key or argument, or the documented behaviour; never silent, a traceback, lost data
or a hang. ``benchmarks/fault_catalogue.py`` prints the same cases as figures."""
import pytest

from fault_catalogue import CASES, Outcome, Shared, run_case


@pytest.fixture(scope="session")
def shared(tmp_path_factory):
    """One tiny dataset (with its stage caches) and tiny trained checkpoints, copied into each case."""
    return Shared(tmp_path_factory.mktemp("fault_catalogue"))


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=[pytest.mark.slow] if c.slow else [])
                                  for c in CASES])
def test_case_is_clear(case, shared, tmp_path):
    verdict, _ = run_case(case, shared, tmp_path / "case")
    assert verdict.outcome is Outcome.CLEAR, f"item {case.item}: {case.what}: {verdict.outcome.value}: {verdict.detail}"
