"""aed-rl experiment: a tiny experiment over a real dm_control collection, end to end, and the shipped files."""
import json
import shutil
from pathlib import Path

import pytest

from aed_rl import experiments as ex
from aed_rl.cli import main
from aed_rl.configs import CONFIGS_DIR
from aed_rl.experiments import pipeline, running
from aed_rl.trainers import load_checkpoint
from aed_rl.trainers import trainer
from aed_rl.trainers.stage_cache import fingerprint


class Killed(Exception):
    """The end of a sitting, in the middle of a run."""


TINY_BUDGET = ["optim.steps=2", "optim.batch_size=2", "vae.steps=2", "vae.batch_size=4", "log_every=1"]


def _make_experiment(directory: Path, name: str, variants: str = 'full = []\n"-MT" = ["ablation=-MT"]') -> Path:
    """A two-task reacher experiment at the tiny preset: 2 demos a task, 2 steps, 1 evaluation episode of 5 steps."""
    path = directory / f"{name}.toml"
    path.write_text(f"""
config = "{CONFIGS_DIR / 'tiny.toml'}"
overrides = {json.dumps(TINY_BUDGET)}
seeds = [0]
[data]
tasks = ["reacher-easy", "reacher-hard"]
episodes_per_task = 2
image_size = 16
[eval]
tasks = ["reacher-easy"]
episodes_per_task = 1
max_steps = 5
[variants]
{variants}
""")
    return path


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    """One output root for the module: the dataset is collected once and shared (runs are keyed apart)."""
    return tmp_path_factory.mktemp("experiments")


@pytest.fixture
def calls(monkeypatch):
    """Counts the runner's calls to ``train`` (their ``resume`` flags) and to the evaluation."""
    seen = {"train": [], "evaluate": 0}
    real_train, real_evaluate = pipeline.train, running.evaluate_checkpoint

    def train(cfg, **kwargs):
        seen["train"].append(kwargs.get("resume"))
        return real_train(cfg, **kwargs)

    def evaluate(*args, **kwargs):
        seen["evaluate"] += 1
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(pipeline, "train", train)
    monkeypatch.setattr(running, "evaluate_checkpoint", evaluate)
    return seen


@pytest.mark.render
def test_experiment_runs_end_to_end_and_a_second_invocation_runs_nothing(out, calls):
    spec = ex.load_experiment(_make_experiment(out, "tiny_e2e"))
    results = ex.run_experiment(spec, out, progress=False)
    assert calls == {"train": [False, False], "evaluate": 2}
    assert all((out / "tiny_e2e" / f"results.{s}").stat().st_size > 0 for s in ("json", "md", "png"))
    saved = json.loads((out / "tiny_e2e" / "results.json").read_text())
    assert list(saved["variants"]) == ["full", "-MT"] and saved["variants"]["-MT"]["overrides"] == ["ablation=-MT"]
    for variant in saved["variants"].values():
        (run,) = variant["runs"]
        assert run["status"] == "evaluated" and run["steps"] == 2 and run["train_seconds"] > 0
        assert load_checkpoint(Path(run["run_dir"]) / "checkpoint.pt")["step"] == 2
        assert variant["episodes"] == 1 and variant["tasks"]["reacher-easy"]["episodes"] == 1
        assert 0 <= variant["mean_success_rate"] <= 1 and len(variant["ci95"]) == 2
    assert saved["variants"]["full"]["runs"][0]["run_dir"] != saved["variants"]["-MT"]["runs"][0]["run_dir"]
    assert "| -MT |" in (out / "tiny_e2e" / "results.md").read_text()

    again = ex.run_experiment(spec, out, progress=False)
    assert calls == {"train": [False, False], "evaluate": 2}  # nothing trained or evaluated again
    assert again["variants"]["full"]["mean_success_rate"] == results["variants"]["full"]["mean_success_rate"]


@pytest.mark.render
def test_a_shorter_evaluation_of_a_run_takes_the_episodes_a_longer_one_ran(out, caplog):
    spec = ex.load_experiment(_make_experiment(out, "tiny_e2e"))
    ex.run_experiment(spec, out, progress=False)
    checkpoint = Path(json.loads((out / "tiny_e2e" / "results.json").read_text())
                      ["variants"]["full"]["runs"][0]["run_dir"]) / "checkpoint.pt"
    longer, shorter = (ex.EvalSpec(tasks=("reacher-easy",), episodes_per_task=n, max_steps=5) for n in (3, 2))
    whole = pipeline.evaluate_checkpoint(checkpoint, longer, checkpoint.parent / f"eval-{longer.key()}", progress=False)
    with caplog.at_level("INFO", logger="aed_rl.collectors.evaluation"):
        part = pipeline.evaluate_checkpoint(checkpoint, shorter, checkpoint.parent / f"eval-{shorter.key()}",
                                            progress=False)
    assert f"2 episodes taken from {checkpoint.parent / f'eval-{longer.key()}'}" in caplog.text
    assert part["records"] == whole["records"][:2]


@pytest.mark.render
def test_another_seed_runs_alone_and_the_report_keeps_the_files_seeds(out, calls):
    spec = ex.load_experiment(_make_experiment(out, "tiny_e2e"))
    ex.run_experiment(spec, out, progress=False)  # seed 0, the file's
    trained, evaluated = len(calls["train"]), calls["evaluate"]
    assert main(["experiment", str(out / "tiny_e2e.toml"), "--out", str(out), "--seeds", "1", "--only", "full",
                 "--no-progress"]) == 0
    assert (len(calls["train"]) - trained, calls["evaluate"] - evaluated) == (1, 1)  # full's seed 1 alone
    saved = json.loads((out / "tiny_e2e" / "results.json").read_text())
    assert [(r["seed"], r["status"]) for r in saved["variants"]["full"]["runs"]] == [(0, "evaluated"), (1, "evaluated")]
    assert [(r["seed"], r["status"]) for r in saved["variants"]["-MT"]["runs"]] == [(0, "evaluated"),
                                                                                   (1, "not started")]
    assert saved["settings"]["seeds"] == "0, 1"
    with pytest.raises(ex.ExperimentError, match=r"seeds \[5\] are not among its seeds \[0\]"):
        ex.run_experiment(spec, out, seeds=[5], progress=False)


@pytest.mark.render
def test_the_pairs_an_experiment_names_are_tested_in_its_report(out):
    path = _make_experiment(out, "tiny_pairs")
    path.write_text(path.read_text().replace("seeds = [0]", 'seeds = [0]\npairs = [["-MT", "full"], ["full", "-MT"]]'))
    results = ex.run_experiment(ex.load_experiment(path), out, progress=False)
    (a, b) = results["pairs"]  # the tiny_e2e runs: the same keys
    against = results["variants"]["-MT"]["vs_reference"]
    assert (a["variant"], a["reference"]) == ("-MT", "full") and a["successes"] == against["successes"]
    assert (b["variant"], b["reference"]) == ("full", "-MT") and b["successes"] == a["successes"][::-1]
    report = (out / "tiny_pairs" / "results.md").read_text()
    assert "## Pairs (a against b" in report and "| -MT | full | 0 |" in report and "| full | -MT | 0 |" in report
    path.write_text(path.read_text().replace('["full", "-MT"]', '["full", "-MT-VC"]'))
    with pytest.raises(ex.ExperimentError, match=r"pairs name unknown variant\(s\) \['-MT-VC'\]"):
        ex.load_experiment(path)


def test_the_report_states_each_variants_own_data_and_evaluation(tmp_path):
    spec = ex.load_experiment(_make_experiment(tmp_path, "sizes", 'full = []\n"more" = ["data.episodes_per_task=3"]\n'
                                                                   '"longer" = ["eval.max_steps=9"]'))
    settings = ex.run_experiment(spec, tmp_path, report_only=True, progress=False)["settings"]
    assert settings["data"] == ("reacher-easy, reacher-hard: 2 scripted demonstrations attempted per task (successful "
                                "ones kept), 16 px views, collection seed 0 (full / longer); reacher-easy, "
                                "reacher-hard: 3 scripted demonstrations attempted per task (successful ones kept), "
                                "16 px views, collection seed 0 (more)")
    assert settings["evaluation"].endswith("at most 9 steps, evaluation seed 0 (longer)")


def test_a_report_waits_while_another_process_writes_it(tmp_path):
    import threading

    from aed_rl.files import exclusive_directory

    spec = ex.load_experiment(_make_experiment(tmp_path, "waits"))
    done = threading.Event()
    report = threading.Thread(target=lambda: (ex.run_experiment(spec, tmp_path, report_only=True, progress=False),
                                              done.set()))
    with exclusive_directory(tmp_path / "waits", "experiment report"):  # the other one, writing its files
        report.start()
        assert not done.wait(1.0) and not (tmp_path / "waits" / "results.json").exists()
    report.join(60)
    assert done.is_set() and (tmp_path / "waits" / "results.json").exists()


def test_exported_runs_hold_no_checkpoint_and_rebuild_the_report_and_the_paired_test(out, tmp_path, capsys):
    spec = ex.load_experiment(_make_experiment(out, "tiny_e2e"))
    results = ex.run_experiment(spec, out, progress=False)  # the runs of the test above, read back
    dest = tmp_path / "docs"
    assert main(["experiment", str(out / "tiny_e2e.toml"), "--out", str(out), "--export", str(dest)]) == 0
    exported = sorted((dest / "runs").iterdir())
    assert [p.name for p in exported] == sorted(Path(v["runs"][0]["run_dir"]).name for v in results["variants"].values())
    files = {p.relative_to(exported[0]).as_posix() for p in exported[0].rglob("*") if p.is_file()}
    assert "checkpoint.pt" not in files and not any(f.startswith("train/") for f in files)
    assert {"run.json", "training.json"} <= files and any(f.endswith("/episodes.jsonl") for f in files)
    capsys.readouterr()
    assert main(["experiment", str(out / "tiny_e2e.toml"), "--out", str(dest), "--report", "--no-progress"]) == 0
    rebuilt = json.loads((dest / "tiny_e2e" / "results.json").read_text())
    for name, variant in results["variants"].items():
        (run,), (again,) = variant["runs"], rebuilt["variants"][name]["runs"]
        assert again["status"] == "evaluated" and again["steps"] == run["steps"] == 2
        assert again["train_seconds"] == run["train_seconds"]
        assert rebuilt["variants"][name]["mean_success_rate"] == variant["mean_success_rate"]
    a, b = (next(p.glob("eval-*")) for p in exported)
    assert main(["compare", str(a), str(b)]) == 0  # the paired test from the exported logs alone
    # exported again: into itself, nothing to do; from runs whose checkpoints (and records) are gone, the
    # records already exported stay
    assert main(["experiment", str(out / "tiny_e2e.toml"), "--out", str(dest), "--export", str(dest)]) == 0
    bare = tmp_path / "bare"
    shutil.copytree(dest / "runs", bare / "runs")
    for record in bare.glob("runs/*/training.json"):
        record.unlink()
    assert main(["experiment", str(out / "tiny_e2e.toml"), "--out", str(bare), "--export", str(dest)]) == 0
    assert all(json.loads(p.joinpath("training.json").read_text())["step"] == 2 for p in exported)


@pytest.mark.render
def test_a_run_trained_again_sets_the_old_checkpoints_evaluations_aside(out, calls):
    spec = ex.load_experiment(_make_experiment(out, "tiny_again", 'full = ["optim.steps=3"]'))
    first = ex.run_experiment(spec, out, progress=False)["variants"]["full"]["runs"][0]
    run_dir = Path(first["run_dir"])
    (old,) = run_dir.glob("eval-*")
    (run_dir / "checkpoint.pt").unlink()  # lost, or an exported run copied back without it
    assert ex.run_experiment(spec, out, progress=False)["variants"]["full"]["runs"][0]["status"] == "evaluated"
    # another evaluation of the run needs the checkpoint: trained again, the old one's evaluation goes aside
    # (else the new one would take its first episode from it)
    again = ex.run_experiment(spec, out, overrides=["eval.episodes_per_task=2"],
                              progress=False)["variants"]["full"]["runs"][0]
    assert calls == {"train": [False, False], "evaluate": 2}
    (stale,) = run_dir.glob("stale-*-eval-*")
    assert stale.name.endswith(old.name) and (stale / "results.json").exists() and not old.exists()
    assert again["status"] == "evaluated" and again["train_seconds"] != first["train_seconds"]


@pytest.mark.render
def test_a_finished_checkpoint_trained_with_other_settings_is_refused(out):
    from aed_rl.trainers import RunRefused, save_checkpoint

    spec = ex.load_experiment(_make_experiment(out, "tiny_changed", 'full = ["optim.steps=1"]'))
    (run,) = ex.plan_runs(spec, out, progress=False)[:1]
    ex.collect_dataset(run.data, out, progress=False)
    checkpoint = pipeline.train_to_budget(run.cfg)
    assert pipeline.train_to_budget(run.cfg) == checkpoint  # finished: reused
    state = load_checkpoint(checkpoint)  # as if the default of history_dropout had changed since it trained
    state["config"]["history_dropout"] = 0.25
    save_checkpoint(checkpoint, **state)
    with pytest.raises(RunRefused, match=r"trained with history_dropout=0.25 \(this run: 0.0\); delete it"):
        pipeline.train_to_budget(run.cfg)


@pytest.mark.render
def test_a_killed_run_resumes_where_it_stopped(out, calls, monkeypatch):
    spec = ex.load_experiment(_make_experiment(out, "tiny_killed"))
    budget = ["optim.steps=4", "checkpoint_every=2"]
    real_step, steps = trainer.train_step, []

    def dies_at_step_3(*args, **kwargs):
        steps.append(1)
        if len(steps) == 3:
            raise Killed
        return real_step(*args, **kwargs)

    monkeypatch.setattr(trainer, "train_step", dies_at_step_3)
    with pytest.raises(Killed):
        ex.run_experiment(spec, out, only=["full"], overrides=budget, progress=False)
    (run, *_) = ex.plan_runs(spec, out, overrides=budget)
    assert load_checkpoint(run.checkpoint)["step"] == 2 and calls["evaluate"] == 0

    results = ex.run_experiment(spec, out, only=["full"], overrides=budget, progress=False)
    assert calls["train"] == [False, True] and calls["evaluate"] == 1
    state = load_checkpoint(run.checkpoint)
    assert state["step"] == 4 and state["train_seconds"] > 0
    assert results["variants"]["full"]["runs"][0]["status"] == "evaluated"
    assert results["variants"]["-MT"]["runs"][0]["status"] == "not started"  # --only: reported, not run


@pytest.mark.render
def test_report_aggregates_what_has_finished_without_running_anything(out, monkeypatch, capsys):
    path = _make_experiment(out, "tiny_report")
    ex.run_experiment(ex.load_experiment(path), out, only=["full"], overrides=["optim.lr=2e-4"], progress=False)

    def refuse(*args, **kwargs):
        raise AssertionError("--report must neither train nor evaluate")

    monkeypatch.setattr(pipeline, "train", refuse)
    for name in ("train_to_budget", "evaluate_checkpoint", "collect_dataset"):
        monkeypatch.setattr(running, name, refuse)
    capsys.readouterr()
    assert main(["experiment", str(path), "--out", str(out), "--report", "--no-progress", "optim.lr=2e-4"]) == 0
    printed = capsys.readouterr().out
    assert "| full |" in printed and "not started" in printed
    report = out / "tiny_report--optim.lr=2e-4"  # the overrides' own report: not the file's settings
    saved = json.loads((report / "results.json").read_text())
    assert saved["variants"]["full"]["runs"][0]["status"] == "evaluated"
    assert saved["variants"]["-MT"]["mean_success_rate"] is None and (report / "results.png").is_file()

    assert main(["experiment", str(path), "--out", str(out), "--report", "--no-progress"]) == 0
    at_file_settings = json.loads((out / "tiny_report" / "results.json").read_text())
    assert at_file_settings["variants"]["full"]["runs"][0]["run_dir"] != saved["variants"]["full"]["runs"][0]["run_dir"]
    assert json.loads((report / "results.json").read_text()) == saved  # not overwritten


def test_report_directories_name_the_overrides_as_a_file_name_can(tmp_path):
    spec = ex.load_experiment("ablation")
    assert ex.report_dir(spec, tmp_path) == tmp_path / "ablation"
    assert ex.report_dir(spec, tmp_path, ["optim.steps=2000"]) == tmp_path / "ablation--optim.steps=2000"
    assert ex.report_dir(spec, tmp_path, ['data.tasks=["reach-v3"]']).name == "ablation--data.tasks=__reach-v3__"
    long = [f"model.width={i}" for i in range(20)]
    assert ex.report_dir(spec, tmp_path, long) == tmp_path / f"ablation--{fingerprint(long)}"


def test_unknown_experiments_variants_and_invalid_configs_are_clear_errors(tmp_path, capsys):
    with pytest.raises(ex.ExperimentError, match=r"unknown experiment 'nope'; available: \[.*'ablation'"):
        ex.load_experiment("nope")
    assert main(["experiment", "nope"]) == 2 and "available" in capsys.readouterr().err
    spec = ex.load_experiment(_make_experiment(tmp_path, "tiny_bad", 'full = []\nbad = ["model.depth=3"]'))
    with pytest.raises(ex.ExperimentError, match=r"unknown variant\(s\) \['nope'\]; variants: \['full', 'bad'\]"):
        ex.run_experiment(spec, tmp_path, only=["nope"])
    with pytest.raises(ex.ExperimentError, match="invalid variant config.*bad.*depth"):
        ex.run_experiment(spec, tmp_path, only=["bad"])
    report = ex.run_experiment(spec, tmp_path, report_only=True)  # an invalid variant is reported as such
    assert report["variants"]["bad"]["runs"][0]["status"] == "invalid"
    assert report["variants"]["full"]["runs"][0]["status"] == "not started"


def test_dataset_keys_change_only_with_a_non_default_collection_setting():
    base = ex.DatasetSpec().key()
    # earlier datasets keep their keys: a field at its default is left out of the key
    assert ex.DatasetSpec(post_success_steps=5, action_noise=0.0).key() == base
    keys = {ex.DatasetSpec(post_success_steps=20).key(), ex.DatasetSpec(post_success_steps=0).key(),
            ex.DatasetSpec(action_noise=0.2).key(), base}
    assert len(keys) == 4
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match=f"post_success_steps must be an int >= 0, got {bad!r}"):
            ex.DatasetSpec(post_success_steps=bad)


def test_evaluation_keys_change_only_with_batched_envs():
    sequential = ex.EvalSpec(tasks=("reach-v3",), max_steps=250)
    assert sequential.key() == "f0a482fd0ad9e5f5"  # its key before EvalSpec had envs: its episodes resume
    assert ex.EvalSpec(tasks=("reach-v3",), max_steps=250, envs=4).key() != sequential.key()
    with pytest.raises(ValueError, match="envs must be a positive int, got 0"):
        ex.EvalSpec(envs=0)


def test_shipped_experiments_resolve_and_share_runs(tmp_path):
    plans = {}
    for path in sorted(ex.EXPERIMENTS_DIR.glob("*.toml")):
        spec = ex.load_experiment(path.stem)
        plans[path.stem] = {(r.variant, r.seed): r for r in ex.plan_runs(spec, tmp_path)}
        for run in plans[path.stem].values():
            assert not run.error, f"{path.stem}: {run.variant}: {run.error}"
            assert run.eval.episodes_per_task >= 20 and run.eval.tasks
    assert set(plans) >= {"ablation", "design_ablations", "transfer", "baselines", "history_dropout", "vae", "dart",
                          "tail", "state_conditioning"}
    assert len(ex.load_experiment("ablation").seeds) >= 2
    ablation, dropout, design, baselines = ({v: r.cfg.run_dir for v, r in plans[n].items()}
                                            for n in ("ablation", "history_dropout", "design_ablations", "baselines"))
    assert ablation[("Full", 0)] == dropout[("Full", 0)] == baselines[("aed", 0)]
    assert ablation[("-MT-VC-AED", 0)] == dropout[("-MT-VC-AED", 0)]
    assert ablation[("-MT", 0)] != ablation[("Full", 0)] != dropout[("Full+drop0.5", 0)]
    # design_ablations trains with history dropout, so it shares history_dropout.toml's ladder
    assert design[("Full", 0)] == dropout[("Full+drop0.5", 0)] == baselines[("aed+drop0.5", 0)]
    assert design[("no sampling (-MT)", 0)] == dropout[("-MT+drop0.5", 0)]
    assert plans["vae"][("Full", 0)].cfg.run_dir == dropout[("Full+drop0.5", 0)]
    clean, noisy = plans["dart"][("Full", 0)], plans["dart"][("DART 0.2", 0)]
    assert clean.cfg.run_dir == dropout[("Full+drop0.5", 0)]
    assert noisy.data.action_noise == 0.2 and noisy.cfg.dataset != clean.cfg.dataset
    for seed in (0, 1):
        usual, tail = plans["tail"][("Full", seed)], plans["tail"][("Tail 20", seed)]
        assert usual.cfg.run_dir == plans["history_dropout"][("Full+drop0.5", seed)].cfg.run_dir
        assert tail.data.post_success_steps == 20 and tail.cfg.dataset != usual.cfg.dataset
        token, actions = (plans["state_conditioning"][(v, seed)] for v in ("Full", "state on actions"))
        assert token.cfg.run_dir == usual.cfg.run_dir != actions.cfg.run_dir
        assert actions.cfg.model_switches()["state_conditioning"] == "token+actions"
        for variant, ablation in (("-MT, state on actions", "-MT"), ("-MT-VC-AED, state on actions", "-AED")):
            ladder = plans["state_conditioning"][(variant, seed)].cfg
            assert ladder.ablation == ablation and ladder.model_switches()["state_conditioning"] == "token+actions"
        # data_scale's and powered's runs at 10 demonstrations a task are state_conditioning's
        for variant, name in (("Full", "state on actions"), ("-MT-VC-AED", "-MT-VC-AED, state on actions")):
            shared = plans["state_conditioning"][(name, seed)].cfg.run_dir
            assert plans["data_scale"][(f"{variant}, 10 demos", seed)].cfg.run_dir == plans["powered"][(variant, seed)].cfg.run_dir == shared
            assert plans["data_scale"][(f"{variant}, 50 demos", seed)].data.episodes_per_task == 50
        assert plans["powered"][("Full", seed)].eval.episodes_per_task == 50
        # DAgger fine-tunes state_conditioning's "state on actions" run: trained once for both
        assert plans["dagger"][("Full, state on actions", seed)].cfg.run_dir == actions.cfg.run_dir
    assert design[("action-only (-MT-VC)", 0)] == dropout[("-MT-VC+drop0.5", 0)]
    alone, joint = plans["transfer"][("targets alone", 0)], plans["transfer"][("targets + auxiliary", 0)]
    assert alone.cfg.dataset != joint.cfg.dataset and alone.eval.tasks == joint.eval.tasks
    assert alone.data.resolved_tasks() == joint.data.resolved_tasks()[:5] == alone.eval.tasks


def test_an_interrupted_dataset_is_redone_but_a_running_collection_is_left_alone(tmp_path):
    from aed_rl.files import DirectoryBusy, exclusive_directory

    spec = ex.DatasetSpec(tasks=("reacher-easy",), episodes_per_task=1, image_size=16, max_steps=200)
    path = tmp_path / f"data-{spec.key()}"
    (path / "steps").mkdir(parents=True)
    (path / "steps" / "partial.memmap").write_bytes(b"x")
    with exclusive_directory(path, "aed-rl collect"):  # a collection still running there
        with pytest.raises(DirectoryBusy, match="in use by another aed-rl collect"):
            ex.collect_dataset(spec, tmp_path, progress=False)
        assert (path / "steps" / "partial.memmap").exists()
    assert ex.collect_dataset(spec, tmp_path, progress=False) == path  # interrupted: redone
    assert not (path / "steps" / "partial.memmap").exists() and (path / "manifest.json").exists()


def test_a_collection_finished_between_the_check_and_the_lock_is_kept(tmp_path, monkeypatch):
    import contextlib

    from aed_rl.files import exclusive_directory

    spec = ex.DatasetSpec(tasks=("reacher-easy",), episodes_per_task=1, image_size=16, max_steps=200)
    path = tmp_path / f"data-{spec.key()}"
    (path / "cache").mkdir(parents=True)
    (path / "cache" / "vae").write_bytes(b"trained")

    @contextlib.contextmanager
    def finished_meanwhile(directory, what):  # the other collection writes its manifest, then lets go
        (path / "manifest.json").write_text("{}")
        with exclusive_directory(directory, what):
            yield directory

    monkeypatch.setattr(pipeline, "exclusive_directory", finished_meanwhile)
    assert ex.collect_dataset(spec, tmp_path, progress=False) == path
    assert (path / "cache" / "vae").read_bytes() == b"trained" and (path / "manifest.json").read_text() == "{}"


def test_an_experiment_names_its_base_config_by_relative_path_absolute_path_or_shipped_name(tmp_path):
    shipped = ex.load_experiment("ablation")  # config = "../demo_cpu.toml", beside the shipped file
    assert shipped.config == str(CONFIGS_DIR / "demo_cpu.toml")
    (tmp_path / "sub").mkdir()
    mine = tmp_path / "mine.toml"
    mine.write_text((CONFIGS_DIR / "tiny.toml").read_text())
    for config, expected in (("../mine.toml", mine), (str(mine), mine), ("tiny", CONFIGS_DIR / "tiny.toml")):
        path = tmp_path / "sub" / "e.toml"
        path.write_text(f'config = "{config}"\nseeds = [0]\n[variants]\nfull = []\n')
        assert ex.load_experiment(path).config == str(expected)
    path.write_text('config = "nope"\nseeds = [0]\n[variants]\nfull = []\n')
    with pytest.raises(ex.ExperimentError, match=r"e\.toml: its base config .*nope is not a file, nor a shipped "
                                                 r"config's name \(\['demo_cpu', 'mt10_cpu', 'tiny'\]\)"):
        ex.load_experiment(path)


def test_the_fine_tuning_table_says_when_two_evaluations_do_not_pair():
    import dataclasses

    from aed_rl.analysis.significance import compare_evaluations

    def records(solved, of):
        return [{"task": "reach-v3", "episode": e, "seed": e, "success": e < solved} for e in range(of)]

    paired = dataclasses.asdict(compare_evaluations(records(2, 4), records(3, 4)))
    other = dataclasses.asdict(compare_evaluations(records(2, 4), records(5, 8)))  # 8 episodes against 4
    table = running._finetune_markdown([
        {"variant": "full", "seed": 0, "finetune": "dagger", "success": [0.5, 0.75], "vs_start": paired},
        {"variant": "full", "seed": 0, "finetune": "more_demos", "success": [0.5, 0.625], "vs_start": other,
         "vs": {"finetune": "dagger", **other}}])
    assert "| 50.0 → 75.0 % | +1 / −0 episodes, p = 1.000 |  |" in table
    assert table.count("not paired (other episodes): 5/8 against 2/4, z-test p = ") == 2


@pytest.mark.slow
@pytest.mark.render
def test_an_experiment_fine_tunes_each_run_with_dagger_then_its_control_and_compares_them(tmp_path):
    path = tmp_path / "ft.toml"
    path.write_text(f"""
config = "{CONFIGS_DIR / 'tiny.toml'}"
overrides = {json.dumps(TINY_BUDGET)}
seeds = [0]
finetune = ["dagger", "more_demos"]
finetune_overrides = ["rounds=1", "final_rollouts=false", "rollout.episodes_per_task=1", "rollout.max_steps=12",
                      "rollout.workers=1", "rollout.envs=1", "train.steps=2", "train.slices=2",
                      "eval.episodes_per_task=1", "eval.max_steps=12", "eval.workers=1", "eval.envs=1"]
[data]
tasks = ["reach-v3"]
episodes_per_task = 2
image_size = 16
max_steps = 100
[eval]
episodes_per_task = 1
max_steps = 12
[variants]
full = []
""")
    spec = ex.load_experiment(path)
    results = ex.run_experiment(spec, tmp_path / "out", progress=False)
    dagger, control = results["finetune"]
    assert (dagger["finetune"], control["finetune"]) == ("dagger", "more_demos")
    assert len(dagger["success"]) == len(control["success"]) == 2  # round 0, round 1
    assert dagger["vs_start"]["paired"] and control["vs"]["finetune"] == "dagger" and control["vs"]["paired"]
    run = ex.plan_runs(spec, tmp_path / "out")[0]
    spent = json.loads((run.finetune_dir("more_demos") / "round-1" / "round.json").read_text())["data"]
    budget = json.loads((run.finetune_dir("dagger") / "round-1" / "round.json").read_text())["data"]
    assert spent["budget"] == budget["expert_env_steps"]
    report = (tmp_path / "out" / "ft" / "finetune.md").read_text()
    assert "| full | 0 | more_demos |" in report and "McNemar p" in report
    # one planned path per fine-tuning, keyed by what changes its results only
    assert run.finetune_dir("dagger").name.startswith("finetune-dagger-")
    assert ex.plan_runs(spec, tmp_path / "out", overrides=["finetune.threads=2"])[0].finetune_dir("dagger") == \
        run.finetune_dir("dagger")
