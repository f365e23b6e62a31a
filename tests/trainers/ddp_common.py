"""What the DDP test's ranks and its single-process reference share (imported by path in the ranks)."""
import dataclasses

import torch

from aed_rl import keys
from aed_rl.data import DemonstrationDataset
from aed_rl.objectives import make_aed_loss, total_loss
from aed_rl.trainers import make_window_sampler, prepare_stages
from aed_rl.trainers.deployment import build_world_model, model_dims
from aed_rl.trainers.training_buffer import state_normalizer

WORLD = 2


def training_batches(cfg) -> tuple[list, dict]:
    """The two halves of one batch of unpadded windows of ``cfg``'s dataset, and the model/loss spec."""
    dataset = DemonstrationDataset(cfg.dataset)
    prepared = prepare_stages(dataset, cfg)
    sampler = make_window_sampler(dataset, cfg, prepared, state_normalizer(dataset))
    # unpadded windows only, so each half's masked mean weighs its samples like the combined batch's
    batch = sampler(torch.tensor([0, 3, 6, 9, 55, 60, 70, 80]))
    assert not batch[keys.ACTION_IS_PAD_KEY].any() and not batch[keys.FUTURE_IS_PAD_KEY].any()
    spec = {"model_config": dataclasses.asdict(cfg.model_config()), "switches": cfg.model_switches(),
            "dims": model_dims(dataset, prepared.latents, prepared.targets, prepared.instructions,
                               prepared.tokenizer.vocab_size, True),
            "loss": cfg.loss_config()}
    return [batch[:4].contiguous(), batch[4:].contiguous()], spec


def loss_module(spec):
    torch.manual_seed(0)
    model = build_world_model(spec["model_config"], spec["switches"], spec["dims"])
    return make_aed_loss(model, spec["loss"])


def half_loss(module, batch, rank):
    torch.manual_seed(100 + rank)  # the same flow times, noise and MT intervals in both settings
    return total_loss(module(batch.clone()))
