"""The frozen stages before world-model training, each cached (:class:`~aed_rl.trainers.StageCache`).

a. the history's dictionary input, every step's past actions (zeros before the
   episode start, as the policy sees them) turned into what the model reads,
   by ``TrainConfig.aggregation_mode()`` (paper App. H.2):
   :func:`fit_tokenizer_stage` (Agg->Tok, Tok->Agg): fit FAST on the Eq. 2
   endpoints (or, Tok->Agg, on the raw interval chunks) and store each step's
   ids ``[N, V, M]``; :func:`aggregation_stage` (MLP): store each step's
   endpoints ``[N, V, d_f]``, no tokenizer;
b. :func:`train_vae_stage`: train the small video VAE on the dataset's frames;
   it is frozen afterwards;
c. :func:`feature_stage`: per-step frozen latents ``[N, R, c_z]``, MT target
   features ``[N, B_z, d_z]`` and per-task instruction embeddings ``[n_tasks, T_c, d_c]``.

:func:`prepare_stages` runs the three in order and returns their products.
Tensors are stored as tensordict memmaps (JSON + raw arrays, no pickle) and read
back checked and read-only (:func:`~aed_rl.data.memmap.open_memmap`): a
truncated file or a NaN in a cache is refused, naming the file.
"""
from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey
from tqdm.auto import tqdm

from aed_rl.data import DemonstrationDataset, MinMaxNormalizer, WindowSampler
from aed_rl.data.memmap import open_memmap
from aed_rl.devices import CPU
from aed_rl.keys import AGGREGATED_ACTION_KEY, IMAGE_KEY, TOKEN_IDS_KEY, TOKEN_MASK_KEY
from aed_rl.modules import (
    AggregationMode,
    ConvTargetEncoder,
    ConvVideoVAE,
    FASTActionTokenizer,
    HashingInstructionEncoder,
    HistoryActionAggregator,
    InstructionEncoder,
    SentenceTransformerInstructionEncoder,
)
from aed_rl.modules.pretrained_fast_tokenizer import PretrainedFASTTokenizer, load_action_tokenizer
from aed_rl.trainers.checkpoint import load_checkpoint, save_checkpoint
from aed_rl.trainers.configuration import FeatureConfig, TokenizerConfig, TrainConfig, VAEConfig
from aed_rl.trainers.stage_cache import StageCache, fingerprint, without_added_fields

__all__ = ["PreparedStages", "prepare_stages", "fit_tokenizer_stage", "aggregation_stage", "train_vae_stage",
           "feature_stage", "make_vae", "make_instruction_encoder", "history_inputs"]


@dataclass
class PreparedStages:
    """What the stages produce for world-model training (``N`` dataset steps).

    Attributes:
        tokenizer: the fitted (or pretrained) FAST tokenizer (``None`` for the MLP encoding).
        token_ids, token_mask: ``long / bool [N, V, M]`` ids of each step's history (``None`` for MLP).
        vae: the frozen video VAE.
        latents: ``float [N, R, c_z]`` its posterior means of every frame.
        targets: ``float [N, B_z, d_z]`` MT target features (``latents`` for ``target_encoder="vae"``).
        instructions: ``float [n_tasks, T_c, d_c]`` embedding of each task's instruction.
        fingerprints: stage name -> cache fingerprint.
        aggregated_actions: ``float [N, V, d_f]`` each step's Eq. 2 endpoints (the MLP encoding's input;
            ``None`` otherwise).
    """

    tokenizer: FASTActionTokenizer | PretrainedFASTTokenizer | None
    token_ids: torch.Tensor | None
    token_mask: torch.Tensor | None
    vae: ConvVideoVAE
    latents: torch.Tensor
    targets: torch.Tensor
    instructions: torch.Tensor
    fingerprints: dict
    aggregated_actions: torch.Tensor | None = None

    def history_features(self) -> dict[NestedKey, torch.Tensor]:
        """The per-step dictionary input, by the key the model reads it under: ``AGGREGATED_ACTION_KEY``
        ``[N, V, d_f]`` (MLP), else ``TOKEN_IDS_KEY`` and ``TOKEN_MASK_KEY`` ``[N, V, M]``."""
        if self.aggregated_actions is not None:
            return {AGGREGATED_ACTION_KEY: self.aggregated_actions}
        return {TOKEN_IDS_KEY: self.token_ids, TOKEN_MASK_KEY: self.token_mask}


@contextmanager
def _reading_cached(path: Path) -> Iterator[None]:
    """Reads the cached artefact ``path``: a truncated, corrupt, non-finite or incomplete one is refused
    with one ``ValueError`` naming the file and saying to delete ``path``."""
    try:
        yield
    except (ValueError, FileNotFoundError, KeyError) as err:
        message = f"{path}: lacks the entry {err}" if isinstance(err, KeyError) else str(err).splitlines()[0]
        raise ValueError(f"{message}; delete {path} to rebuild this stage") from err


def history_inputs(dataset: DemonstrationDataset, cfg: TrainConfig, chunk: int = 4096,
                   normalizer: MinMaxNormalizer | None = None) -> torch.Tensor:
    """Every step's aggregated history, as :class:`~aed_rl.modules.HistoryActionAggregator` gives it online
    (``mode=cfg.aggregation_mode()``, actions normalised by ``normalizer``, default ``dataset.normalizer``):
    the Eq. 2 endpoints ``[N, V, d_f]`` (Agg->Tok, MLP) or the raw interval chunks ``[N, V, k, d_f]`` (Tok->Agg)."""
    mc = cfg.model_config()
    sampler = WindowSampler(dataset, history=mc.history, intervals=mc.intervals, horizon=mc.horizon,
                            with_images=False, with_instruction=False, normalizer=normalizer)
    aggregator = HistoryActionAggregator(cfg.tokenizer.summed_dimensions(dataset.manifest.arm_mask), mc.intervals,
                                         mode=cfg.aggregation_mode())
    rows = torch.arange(len(dataset))
    out = [aggregator(sampler(rows[i:i + chunk])).get(aggregator.out_keys[0]) for i in range(0, len(dataset), chunk)]
    return torch.cat(out)


def fit_tokenizer_stage(dataset: DemonstrationDataset, cfg: TrainConfig, cache: StageCache
                        ) -> tuple[FASTActionTokenizer, torch.Tensor, torch.Tensor, str]:
    """Stage a (Agg->Tok, Tok->Agg) -> ``(tokenizer, ids [N, V, M], mask [N, V, M], fingerprint)``.

    FAST fits on all ``N V`` endpoints (``T = 1``) or interval chunks (``T = k``) of :func:`history_inputs`;
    with ``tokenizer.pretrained`` the pretrained tokenizer encodes them as it is.
    """
    mc = cfg.model_config()
    key = fingerprint("tokenizer", cache.dataset_key(dataset), _tokenizer_settings(cfg), mc.history, mc.intervals,
                      mc.dictionary_size, mc.max_tokens)

    def build(directory: Path) -> None:
        inputs = history_inputs(dataset, cfg)
        if cfg.tokenizer.pretrained:
            steps = 1 if cfg.tokenizer.aggregation == "agg_tok" else mc.interval
            tokenizer = PretrainedFASTTokenizer.from_pretrained(cfg.tokenizer.pretrained, time_steps=steps,
                                                                action_dim=dataset.manifest.action_dim,
                                                                max_tokens=mc.max_tokens)
        else:
            tokenizer = _fit_tokenizer(inputs, cfg)
        ids, mask = tokenizer.encode(inputs)
        tokenizer.save(directory / "tokenizer")
        TensorDict({"ids": ids, "mask": mask}, batch_size=[len(dataset)]).memmap(directory / "ids")

    path = cache.get_or_build("tokenizer", key, build)
    with _reading_cached(path):
        ids = open_memmap(path / "ids", rows=len(dataset))
        return load_action_tokenizer(path / "tokenizer"), ids["ids"], ids["mask"], key


def _fit_tokenizer(inputs: torch.Tensor, cfg: TrainConfig) -> FASTActionTokenizer:
    """FAST fitted on the history inputs ``[N, V, ...]``, its arguments' errors naming their config keys."""
    mc = cfg.model_config()
    try:
        return FASTActionTokenizer.fit(inputs.flatten(0, 1), scale=cfg.tokenizer.scale, vocab_size=mc.dictionary_size,
                                       max_tokens=mc.max_tokens, min_frequency=cfg.tokenizer.min_frequency)
    except ValueError as err:
        raise ValueError(f"tokenizer stage: {err} (vocab_size is model.dictionary_size={mc.dictionary_size}, "
                         f"scale is tokenizer.scale={cfg.tokenizer.scale})") from err


def _tokenizer_settings(cfg: TrainConfig) -> dict:
    """``cfg.tokenizer`` as its stage's fingerprint reads it: the fields added later left out at the value they
    had before, a pretrained tokenizer known by its files' content (not their path)."""
    settings = without_added_fields(dataclasses.asdict(cfg.tokenizer), TokenizerConfig.ADDED_FIELDS)
    if cfg.tokenizer.pretrained:
        settings["pretrained"] = _directory_hash(Path(cfg.tokenizer.pretrained))
    return settings


def _directory_hash(directory: Path) -> str:
    """SHA-256 over the names and contents of a directory's files (``FileNotFoundError`` naming a missing one)."""
    if not directory.is_dir():
        raise FileNotFoundError(f"tokenizer.pretrained={str(directory)!r}: no such directory")
    digest = hashlib.sha256()
    for path in sorted(p for p in directory.iterdir() if p.is_file()):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def aggregation_stage(dataset: DemonstrationDataset, cfg: TrainConfig, cache: StageCache
                      ) -> tuple[torch.Tensor, str]:
    """Stage a (MLP encoding) -> ``(endpoints [N, V, d_f], fingerprint)``; no tokenizer is fitted."""
    mc = cfg.model_config()
    added = without_added_fields({"absolute_actions": cfg.tokenizer.absolute_actions}, TokenizerConfig.ADDED_FIELDS)
    key = fingerprint("aggregation", cache.dataset_key(dataset), mc.history, mc.intervals, *added.items())

    def build(directory: Path) -> None:
        TensorDict({"endpoints": history_inputs(dataset, cfg)}, batch_size=[len(dataset)]).memmap(directory / "steps")

    path = cache.get_or_build("aggregation", key, build)
    with _reading_cached(path):
        return open_memmap(path / "steps", rows=len(dataset))["endpoints"], key


def make_vae(image_size: int, cfg: VAEConfig) -> ConvVideoVAE:
    """The VAE that ``cfg`` describes (untrained)."""
    return ConvVideoVAE(image_size, latent_channels=cfg.latent_channels, width=cfg.width, stages=cfg.stages,
                        kl_weight=cfg.kl_weight)


def train_vae_stage(dataset: DemonstrationDataset, cfg: TrainConfig, cache: StageCache,
                    device: torch.device = CPU) -> tuple[ConvVideoVAE, str]:
    """Stage b -> ``(frozen VAE on the CPU, fingerprint)``; Adam on uniformly drawn frames, on ``device``."""
    key = fingerprint("vae", cache.dataset_key(dataset), dataclasses.asdict(cfg.vae), cfg.seed)
    image_size = dataset.manifest.image_size

    def build(directory: Path) -> None:
        torch.manual_seed(cfg.seed)
        vae = make_vae(image_size, cfg.vae).to(device)
        frames = dataset.steps.get(IMAGE_KEY)
        optimizer = torch.optim.Adam(vae.parameters(), lr=cfg.vae.lr)
        generator = torch.Generator().manual_seed(cfg.seed)
        bar = tqdm(range(cfg.vae.steps), desc="vae", disable=not cfg.progress, leave=False)
        for _ in bar:
            batch = frames.index_select(0, torch.randint(len(frames), (cfg.vae.batch_size,), generator=generator))
            losses = vae.loss(batch.to(device, non_blocking=True))
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            optimizer.step()
            bar.set_postfix(recon=f"{losses['loss_recon'].item():.4f}")
        save_checkpoint(directory / "vae.pt", step=cfg.vae.steps, model=vae.cpu().state_dict(),
                        config=dataclasses.asdict(cfg.vae), image_size=image_size,
                        recon=float(losses["loss_recon"].detach()))

    path = cache.get_or_build("vae", key, build)
    vae = make_vae(image_size, cfg.vae)
    with _reading_cached(path):
        vae.load_state_dict(load_checkpoint(path / "vae.pt")["model"])
    return vae.freeze(), key


def make_instruction_encoder(cfg: FeatureConfig) -> InstructionEncoder:
    """The instruction encoder that ``cfg`` names."""
    if cfg.instruction_encoder == "sentence":
        return SentenceTransformerInstructionEncoder()
    return HashingInstructionEncoder(embed_dim=cfg.text_dim)


@torch.no_grad()
def feature_stage(dataset: DemonstrationDataset, cfg: TrainConfig, cache: StageCache, vae: ConvVideoVAE,
                  vae_key: str, device: torch.device = CPU) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]:
    """Stage c -> ``(latents [N, R, c_z], targets [N, B_z, d_z], instructions [n_tasks, T_c, d_c], fingerprint)``,
    on the CPU (the encoders run on ``device``)."""
    fc = cfg.features
    key = fingerprint("features", cache.dataset_key(dataset), vae_key, dataclasses.asdict(fc))

    def build(directory: Path) -> None:
        frames = dataset.steps.get(IMAGE_KEY)
        target = ConvTargetEncoder(dataset.manifest.image_size, feature_dim=fc.target_dim,
                                   stages=fc.target_stages, seed=cfg.seed) if fc.target_encoder == "conv" else None
        vae.to(device)  # in place; back to the CPU below
        target = target.to(device) if target is not None else None
        latents, targets = [], []
        for i in tqdm(range(0, len(frames), fc.batch_size), desc="features", disable=not cfg.progress, leave=False):
            chunk = frames[i:i + fc.batch_size].to(device, non_blocking=True)
            latents.append(vae.encode(chunk).cpu())
            if target is not None:
                targets.append(target(chunk).cpu())
        vae.cpu()
        out = TensorDict({"latents": torch.cat(latents)}, batch_size=[len(frames)])
        if target is not None:
            out["targets"] = torch.cat(targets)
        out.memmap(directory / "steps")
        instructions = make_instruction_encoder(fc)(list(dataset.manifest.instructions))
        TensorDict({"instructions": instructions}, batch_size=[len(instructions)]).memmap(directory / "tasks")

    path = cache.get_or_build("features", key, build)
    with _reading_cached(path):
        steps = open_memmap(path / "steps", rows=len(dataset))
        latents = steps["latents"]
        targets = steps["targets"] if "targets" in steps.keys() else latents
        instructions = open_memmap(path / "tasks", rows=len(dataset.manifest.instructions))["instructions"]
    return latents, targets, instructions, key


def prepare_stages(dataset: DemonstrationDataset, cfg: TrainConfig, device: torch.device = CPU) -> PreparedStages:
    """Run (or load from the cache) stages a, b, c; the VAE and the encoders run on ``device``, what they give
    back (the frozen VAE, the features) is on the CPU."""
    cache = StageCache(cfg.cache_dir or Path(dataset.path) / "cache")
    tokenizer = ids = mask = aggregated = None
    if cfg.aggregation_mode() is AggregationMode.MLP:
        aggregated, history_key = aggregation_stage(dataset, cfg, cache)
        fingerprints = {"aggregation": history_key}
    else:
        tokenizer, ids, mask, history_key = fit_tokenizer_stage(dataset, cfg, cache)
        fingerprints = {"tokenizer": history_key}
    vae, vae_key = train_vae_stage(dataset, cfg, cache, device)
    latents, targets, instructions, feat_key = feature_stage(dataset, cfg, cache, vae, vae_key, device)
    return PreparedStages(tokenizer=tokenizer, token_ids=ids, token_mask=mask, vae=vae, latents=latents,
                          targets=targets, instructions=instructions, aggregated_actions=aggregated,
                          fingerprints={**fingerprints, "vae": vae_key, "features": feat_key})
