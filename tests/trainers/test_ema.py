import pytest
import torch

from aed_rl.trainers import OptimConfig, load_checkpoint, train
from aed_rl.trainers.ema import make_ema
from aed_rl.trainers.policy_loading import deployed_weights


def test_ema_copies_then_averages_with_the_warmed_up_decay():
    net = torch.nn.Linear(1, 1, bias=False)
    ema = make_ema(net, decay=0.5)
    expected = None
    for n, w in enumerate([2.0, 4.0, 8.0]):
        net.weight.data.fill_(w)
        ema.update_parameters(net)
        d = min(0.5, (1 + n) / (10 + n))  # n-th update after n earlier ones; the first copies
        expected = w if expected is None else d * expected + (1 - d) * w
        assert ema.module.weight.item() == pytest.approx(expected)
    assert expected == pytest.approx((2 / 11 * 2 + 9 / 11 * 4) * 3 / 12 + 9 / 12 * 8)
    assert not ema.module.weight.requires_grad


@pytest.mark.parametrize("decay", [1.0, -0.1])
def test_decay_outside_the_unit_interval_is_refused(decay):
    with pytest.raises(ValueError, match="ema_decay"):
        OptimConfig(ema_decay=decay)


def test_the_checkpoint_deploys_the_ema_weights(tmp_path, tiny_dataset, tiny_config):
    state = load_checkpoint(train(tiny_config(optim=OptimConfig(steps=3, batch_size=4, ema_decay=0.99))).checkpoint)
    deployed = deployed_weights(state)
    assert deployed.keys() == state["model"].keys()
    assert int(state["ema"]["n_averaged"]) == 3
    changed = [name for name, value in deployed.items() if not torch.equal(value, state["model"][name])]
    assert changed  # the average lags the last iterate
