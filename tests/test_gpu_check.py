"""``benchmarks/gpu_check.py``: its CPU smoke run prints the table the GPU run will, a training batch that does not
fit falls back to a smaller one, and ``gpu_check.sh`` refuses clearly where no GPU is visible; the device smoke
run that ``gpu_check.sh`` starts with passes its checks on the CPU."""
import argparse
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
K_STEPS = (1, 4, 10, 15)


@pytest.fixture
def gpu_check(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # it imports its sibling bench_inference
    return importlib.import_module("gpu_check")


def _table(text: str) -> tuple[list[str], list[list[str]]]:
    """The Markdown table in ``text``: its header and its rows (the separator left out)."""
    lines = [[cell.strip() for cell in line.strip()[1:-1].split("|")] for line in text.splitlines()
             if line.startswith("|")]
    assert lines[1] == ["---"] * len(lines[0])
    return lines[0], lines[2:]


def test_the_cpu_smoke_run_prints_every_row(gpu_check, capsys):
    gpu_check.main(["--device", "cpu", "--preset", "tiny", "--warmup", "1", "--repeats", "2", "--train-steps", "1"])
    header, rows = _table(capsys.readouterr().out)
    assert header == list(gpu_check.COLUMNS) and "(paper +4.3 %)" in header[5]
    assert all(len(r) == len(header) for r in rows)
    chunks, training = rows[:8], rows[8:]
    assert [(r[0], int(r[1]), r[2]) for r in chunks] == (
        [("chunk, no AED", k, "1") for k in K_STEPS] + [("chunk, AED", k, "1") for k in K_STEPS])
    assert all(float(r[3]) > 0 and r[7] == "—" for r in chunks)  # no GPU memory to report on a CPU
    baseline, aed = chunks[:4], chunks[4:]
    assert [r[4] for r in aed] == ["167", "285", "521", "709"] and {r[4] for r in baseline} == {"—"}
    for with_aed, without in zip(aed, baseline):  # this run's AED median over its no-AED median (ms shown to 0.1)
        overhead = float(with_aed[5].removesuffix(" %"))
        exact = 100 * (float(with_aed[3]) / float(without[3]) - 1)
        assert abs(overhead - exact) <= 0.1 + 5 * (float(with_aed[3]) + float(without[3])) / float(without[3]) ** 2
    assert [r[0] for r in training] == ["train step, bf16 weights, fused AdamW",
                                        "train step, fp32 weights + bf16 autocast, fused AdamW"]
    for r in training:
        batch, ms, samples = int(r[2]), float(r[3]), float(r[6])
        assert batch == 2  # the largest default batch fits the tiny preset
        # ms is shown to 1 and samples/s to 0.01: the true ms lies within ms ± 0.5
        assert batch / (ms + 0.5) * 1e3 - 0.005 <= samples <= batch / (ms - 0.5) * 1e3 + 0.005


def test_a_training_batch_that_does_not_fit_falls_back(gpu_check, monkeypatch, capsys):
    tried = []

    def training_ms(cfg, device, batch, *, bf16_weights, steps):
        tried.append(batch)
        if batch > 2:
            raise torch.OutOfMemoryError("CUDA out of memory")
        return 400.0, "70.2"

    monkeypatch.setattr(gpu_check, "training_ms", training_ms)
    args = argparse.Namespace(train_batches=[1, 4, 2], train_steps=3)
    gpu_check.training_row(args, None, torch.device("cpu"), "train", bf16_weights=True)
    assert tried == [4, 2]  # largest first, stopping at the first that fits
    assert _table("| h |\n| --- |\n" + capsys.readouterr().out)[1] == [
        ["train", "—", "2", "400", "—", "—", "5.00", "70.2"]]
    args.train_batches = [8]
    gpu_check.training_row(args, None, torch.device("cpu"), "train", bf16_weights=False)
    assert capsys.readouterr().out.strip() == "| train | — | 8 | out of memory | — | — | — | — |"


@pytest.mark.skipif(torch.cuda.is_available(), reason="with a GPU the script runs the whole paper-preset check")
def test_the_shell_script_refuses_without_a_gpu():
    done = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh")], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHON": sys.executable})  # this test's interpreter
    assert done.returncode == 2 and done.stdout == ""
    assert "gpu_check: no CUDA GPU is visible to torch" in done.stderr and "nothing was measured" in done.stderr


def test_the_device_smoke_run_passes_on_the_cpu(monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    importlib.import_module("device_smoke").main(["--device", "cpu"])
    lines = capsys.readouterr().out.splitlines()
    assert sum(line.startswith("ok ") for line in lines) == 6 and not any("FAILED" in line for line in lines)
