"""``activation_checkpointing``: the same loss and gradients with each joint layer recomputed in backward, fewer
tensors kept for it; refused for a policy without joint layers."""
import pytest
import torch

from aed_rl.objectives import total_loss
from aed_rl.trainers import RunRefused, train
from tests.tiny_runs import training_parts


def _saved_tensors(fn) -> int:
    count = 0

    def pack(tensor):
        nonlocal count
        count += 1
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss = fn()
    return loss, count


def test_recomputed_layers_give_the_same_gradients_and_keep_fewer_tensors(tiny_config, tiny_dataset):
    batch, network, loss_module = training_parts(tiny_config(), [0, 5, 31, 60])
    results = []
    for on in (False, True):
        network.mot.activation_checkpointing = on
        torch.manual_seed(1)  # the same flow times, noise and intervals
        loss, saved = _saved_tensors(lambda: total_loss(loss_module(batch.clone())))
        network.zero_grad(set_to_none=True)
        loss.backward()
        results.append((loss.detach(), [p.grad.clone() for p in network.parameters() if p.grad is not None], saved))
    (plain_loss, plain_grads, plain_saved), (ckpt_loss, ckpt_grads, ckpt_saved) = results
    torch.testing.assert_close(ckpt_loss, plain_loss)
    assert len(ckpt_grads) == len(plain_grads)
    for a, b in zip(ckpt_grads, plain_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    assert ckpt_saved < plain_saved  # each joint layer keeps its inputs only


def test_a_policy_without_joint_layers_is_refused(tiny_config, tiny_dataset):
    with pytest.raises(RunRefused, match="activation_checkpointing: policy='act' has no joint transformer layers"):
        train(tiny_config("policy=act", activation_checkpointing=True))
