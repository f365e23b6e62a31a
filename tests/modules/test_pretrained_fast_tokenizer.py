"""A pretrained FAST tokenizer in the Hugging Face processor layout: a small byte-level BPE trained and saved
here the way FAST's ``UniversalActionProcessor.fit`` saves one, then loaded and used as it is."""
import json
import math

import pytest
import torch
from tokenizers import ByteLevelBPETokenizer
from tokenizers.trainers import BpeTrainer

from aed_rl.modules.pretrained_fast_tokenizer import (
    PretrainedFASTTokenizer,
    action_tokenizer_from_state,
    load_action_tokenizer,
)
from aed_rl.modules import FASTActionTokenizer

MIN_TOKEN = -20  # the coefficients of actions in [-1, 1] at scale 10 lie in [-20, 20] for T <= 4


def _processor_dir(tmp_path, **config):
    """``processor_config.json`` and ``tokenizer.json`` as FAST writes them: a byte-level BPE whose alphabet is
    every shifted coefficient, trained on DCT strings of random chunks."""
    g = torch.Generator().manual_seed(0)
    words = []
    for _ in range(300):
        x = (torch.rand(2, 2, generator=g) * 2 - 1).double()
        c = torch.round(torch.tensor([[1, 1], [1, -1]], dtype=torch.float64) / math.sqrt(2) @ x * 10)
        words.append("".join(chr(int(v) - MIN_TOKEN) for v in c.flatten()))
    bpe = ByteLevelBPETokenizer()
    trainer = BpeTrainer(vocab_size=300, min_frequency=2, show_progress=False,
                         initial_alphabet=[chr(i) for i in range(41)])
    bpe._tokenizer.train_from_iterator(words, trainer=trainer)
    directory = tmp_path / "fast"
    directory.mkdir(parents=True)
    bpe._tokenizer.save(str(directory / "tokenizer.json"))
    (directory / "processor_config.json").write_text(json.dumps(
        {"processor_class": "UniversalActionProcessor", "scale": 10, "vocab_size": 300, "min_token": MIN_TOKEN,
         "time_horizon": None, "action_dim": None} | config))
    return directory


def test_endpoints_round_trip_on_the_quantisation_grid_and_chunks_through_the_dct(tmp_path):
    directory = _processor_dir(tmp_path)
    tok = PretrainedFASTTokenizer.from_pretrained(directory, time_steps=1, action_dim=2, max_tokens=6)
    # T = 1: the DCT is the identity; 0.5 and -0.3 are 5 and -3 at scale 10: exact round trip
    endpoints = torch.tensor([[0.5, -0.3], [1.0, -1.0], [0.04, 0.0]])
    ids, mask = tok.encode(endpoints)
    assert ids.shape == mask.shape == (3, 6) and bool((ids[~mask] == tok.pad_id).all())
    decoded, ok = tok.decode(ids, mask)
    assert ok.all()
    torch.testing.assert_close(decoded, torch.tensor([[0.5, -0.3], [1.0, -1.0], [0.0, 0.0]]))  # 0.04 -> 0
    # T = 2: c = round(10 * [x0 + x1, x0 - x1] / sqrt 2); decoded = idct(c / 10), by hand
    chunk = PretrainedFASTTokenizer.from_pretrained(directory, time_steps=2, action_dim=2, max_tokens=6)
    x = torch.tensor([[[0.1, 0.2], [0.3, 0.4]]])
    ids, mask = chunk.encode(x)
    decoded, ok = chunk.decode(ids, mask)
    c = torch.tensor([[round(0.4 / math.sqrt(2) * 10), round(0.6 / math.sqrt(2) * 10)],
                      [round(-0.2 / math.sqrt(2) * 10), round(-0.2 / math.sqrt(2) * 10)]]) / 10  # [[3, 4], [-1, -1]]
    expected = torch.stack([(c[0] + c[1]) / math.sqrt(2), (c[0] - c[1]) / math.sqrt(2)])
    assert ok.all()
    torch.testing.assert_close(decoded[0], expected.float())
    # the string BPE reads: frequency-major, min_token subtracted
    assert chunk._strings(x.double().numpy()) == ["".join(chr(v - MIN_TOKEN) for v in (3, 4, -1, -1))]


def test_a_saved_tokenizer_and_its_state_load_back_and_bad_input_is_named(tmp_path):
    directory = _processor_dir(tmp_path)
    tok = PretrainedFASTTokenizer.from_pretrained(directory, time_steps=1, action_dim=2, max_tokens=6)
    endpoints = torch.rand(20, 2) * 2 - 1
    again = load_action_tokenizer(tok.save(tmp_path / "saved"))
    restored = action_tokenizer_from_state(tok.state_dict())
    for other in (again, restored):
        assert isinstance(other, PretrainedFASTTokenizer)
        assert all(torch.equal(a, b) for a, b in zip(tok.encode(endpoints), other.encode(endpoints)))
    fitted = FASTActionTokenizer.fit(endpoints, vocab_size=64, max_tokens=6)
    assert isinstance(action_tokenizer_from_state(fitted.state_dict()), FASTActionTokenizer)
    assert isinstance(load_action_tokenizer(fitted.save(tmp_path / "fitted")), FASTActionTokenizer)
    # an unknown id, or too few coefficients, fails with NaN
    ids, mask = tok.encode(endpoints[:2])
    ids[0, 0], mask[1, 1:] = tok.vocab_size + 5, False
    mask[1, 0] = True
    decoded, ok = tok.decode(ids, mask)
    assert not ok[0] and decoded[0].isnan().all()
    # a coefficient outside the BPE's alphabet would be dropped without a word: warned, and it does not decode
    with pytest.warns(UserWarning, match="1 distinct sequence.* outside the tokenizer's alphabet"):
        ids, mask = tok.encode(torch.tensor([[0.5, -0.3], [3.0, -3.0], [0.5, -0.3]]))
    assert tok.decode(ids, mask)[1].tolist() == [True, False, True]
    with pytest.raises(ValueError, match=r"trailing shape \(2,\)"):
        tok.encode(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="action_dim=7, this run's is 2"):
        PretrainedFASTTokenizer.from_pretrained(_processor_dir(tmp_path / "b", action_dim=7), time_steps=1,
                                                action_dim=2, max_tokens=6)
    (directory / "tokenizer.json").unlink()
    with pytest.raises(FileNotFoundError, match="tokenizer.json not found"):
        PretrainedFASTTokenizer.from_pretrained(directory, time_steps=1, action_dim=2, max_tokens=6)


@pytest.mark.filterwarnings("ignore:PretrainedFASTTokenizer.encode")
def test_a_run_on_the_pretrained_tokenizer_deploys_it_and_computes_online_what_it_cached(tmp_path, tiny_dataset,
                                                                                          tiny_config):
    import shutil

    from aed_rl import keys
    from aed_rl.trainers import load_policy, make_window_sampler, prepare_stages, train
    from aed_rl.trainers.training_buffer import state_normalizer

    directory = _processor_dir(tmp_path)
    cfg = tiny_config(f"tokenizer.pretrained={directory}", "optim.steps=2")
    policy = load_policy(train(cfg).checkpoint)
    assert isinstance(policy.tokenizer, PretrainedFASTTokenizer) and policy.tokenizer.time_steps == 1
    assert policy.tokenizer.vocab_size == PretrainedFASTTokenizer.from_pretrained(
        directory, time_steps=1, action_dim=4, max_tokens=8).vocab_size  # the file's vocabulary, not refitted
    prepared = prepare_stages(tiny_dataset, cfg)
    batch = make_window_sampler(tiny_dataset, cfg, prepared, state_normalizer(tiny_dataset))(torch.arange(len(tiny_dataset)))
    online = policy.history_inputs(batch[keys.HISTORY_ACTION_KEY])
    for key in (keys.TOKEN_IDS_KEY, keys.TOKEN_MASK_KEY):
        assert torch.equal(online[key], batch[key]), key
    # the stage knows the tokenizer by its files: moved, the cache is reused; changed, it is not
    moved = shutil.copytree(directory, tmp_path / "elsewhere")
    same = prepare_stages(tiny_dataset, tiny_config(f"tokenizer.pretrained={moved}"))
    assert same.fingerprints["tokenizer"] == prepared.fingerprints["tokenizer"]
    config = json.loads((moved / "processor_config.json").read_text())
    (moved / "processor_config.json").write_text(json.dumps(config | {"scale": 5}))
    other = prepare_stages(tiny_dataset, tiny_config(f"tokenizer.pretrained={moved}"))
    assert other.fingerprints["tokenizer"] != prepared.fingerprints["tokenizer"]
