"""Experiment run keys of unchanged configs stay the same: the values below were computed before the policy
kinds became a registry (``TrainConfig.model`` typed); a change of ``config_to_dict`` output would move every
finished run to a new key."""
from pathlib import Path

import pytest

from aed_rl.configs import CONFIGS_DIR as CONFIGS
from aed_rl.experiments import DatasetSpec, load_experiment, plan_runs, run_key
from aed_rl.trainers import TrainConfig, load_config

#: (experiment, variant) -> run key of seed 0
VARIANT_KEYS = {
    ("baselines", "aed"): "e9d91b2ca02d1329",
    ("baselines", "aed+drop0.5"): "29c58584cc7bc4ba",
    ("baselines", "flow_matching"): "511e7dd5765e496e",
    ("baselines", "flow_matching, state on actions"): "c6c08878c900aec7",
    ("baselines", "act"): "1d4f3e8a9f94f1e7",
    ("baselines", "diffusion"): "fbc3673166dc8077",
    ("ablation", "-MT-VC-AED"): "dcbc634076b3ea0e",
    ("design_ablations", "MLP"): "09b3b065f98a6a86",
    ("design_ablations", "Tok->Agg"): "9d3b257ea2329639",
    ("design_ablations", "cross-attn"): "ab4e17f58193ed00",
    ("design_ablations", "vision-only"): "8b2d87facf2fafa6",
    ("state_conditioning", "-MT-VC-AED, state on actions"): "b19b6263476aa52b",
}


def test_the_run_key_of_the_mt10_config_is_unchanged():
    assert run_key(load_config(TrainConfig, CONFIGS / "mt10_cpu.toml", []), DatasetSpec()) == "7e312b5608b21d05"


@pytest.mark.parametrize("experiment, variant", sorted(VARIANT_KEYS))
def test_the_run_keys_of_experiment_variants_are_unchanged(tmp_path, experiment, variant):
    runs = plan_runs(load_experiment(CONFIGS / "experiments" / f"{experiment}.toml"), tmp_path, progress=False)
    (run,) = [r for r in runs if r.variant == variant and r.seed == 0]
    assert Path(run.cfg.run_dir).name == VARIANT_KEYS[experiment, variant]


def test_a_command_line_profile_is_a_base_the_variants_still_vary(tmp_path):
    # the reference profile sets the dictionary's encoding and the interval sampler, which design_ablations'
    # variants vary: after the variants' overrides it made four of them one run; before them, each differs
    runs = plan_runs(load_experiment("design_ablations"), tmp_path, overrides=["profile=reference"], progress=False)
    by_variant = {r.variant: r for r in runs if r.seed == 0}
    assert len({r.cfg.run_dir for r in by_variant.values()}) == len(by_variant)
    assert by_variant["MLP"].cfg.model["action_encoding"] == "mlp"
    assert by_variant["Full"].cfg.model["action_encoding"] == "tokens_projected"
    # data_scale's variants set nothing of the profile: the keys its runs have under either order
    keys = {r.variant: Path(r.cfg.run_dir).name for r in plan_runs(load_experiment("data_scale"), tmp_path,
                                                                     overrides=["profile=reference"], progress=False)
            if r.seed == 0}
    assert keys["Full, 10 demos"] == "0d621072a36ae39f" and keys["-MT-VC-AED, 10 demos"] == "fb4e4020656314fa"


def test_variants_that_are_one_run_are_refused(tmp_path):
    from aed_rl.experiments import ExperimentError

    with pytest.raises(ExperimentError, match=r"variants 'Full' and '-MT' are one run .*: under the overrides "
                                              r"\['ablation=-MT'\], which replace what the variants set"):
        plan_runs(load_experiment("ablation"), tmp_path, overrides=["ablation=-MT"], progress=False)
    same = tmp_path / "same.toml"
    same.write_text('config = "tiny"\nseeds = [0]\n[variants]\na = ["optim.lr=0.001"]\nb = ["optim.lr=1e-3"]\n')
    with pytest.raises(ExperimentError, match="variants 'a' and 'b' are one run .*: their overrides come to the "
                                              "same config"):
        plan_runs(load_experiment(same), tmp_path, progress=False)
