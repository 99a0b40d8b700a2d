"""Training: a tiny data set overfits, checkpoints resume bit-exactly, the CLI writes what it promises."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from policy_support import tiny_cfg
from safetensors.torch import load_file

from egoguide.hw.testing import one_thread
from egoguide.workstation.policy.train import Trainer

WRIST = "synthetic:wrist?episodes=2&length=12&size=16"


def test_a_tiny_dataset_overfits(tmp_path):
    cfg = tiny_cfg(steps=400, batch_size=64, lr=3e-3)
    cfg.data.val_fraction = 0.0
    cfg.model.noise_samples = 4
    with one_thread():
        tr = Trainer("base", WRIST, tmp_path, cfg, progress=False)
        tr.fit()
    losses = np.array([h["loss"] for h in tr.history])
    assert losses[:5].mean() / losses[-20:].mean() > 10, (losses[:5].mean(), losses[-20:].mean())


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("kind", ["base", "gerp"])
def test_checkpoint_resumes_to_the_same_state(tmp_path, kind):
    data = "synthetic:gate?episodes=6&length=16&size=16"
    base = None
    with one_thread():
        if kind == "gerp":
            base = tmp_path / "base"
            Trainer("base", data, base, tiny_cfg(steps=4), progress=False).fit()
        # gerp: the composed loss is on from step 2, so the resumed half runs the full GERP loss
        cfg = tiny_cfg(steps=8, save_every=4, batch_size=8, act_warmup_frac=0.25, act_ramp_frac=0.25)
        cfg.data.augment = True  # augmentation seeds must replay too
        a = tmp_path / "a"
        Trainer(kind, data, a, cfg, base=base, progress=False).fit()
        b = tmp_path / "b"
        (b / "checkpoints").mkdir(parents=True)
        shutil.copytree(a / "checkpoints" / "step_0000004", b / "checkpoints" / "step_0000004")
        (b / "checkpoints" / "latest").write_text("step_0000004\n")
        shutil.copy(a / "metrics.csv", b / "metrics.csv")
        tb = Trainer(kind, data, b, tiny_cfg(steps=8), base=base, resume=True, progress=False)
        assert tb.step == 4
        tb.fit()
    for name in ("model.safetensors", "ema.safetensors", "optimizer.safetensors"):
        x = load_file(str(a / "checkpoints" / "step_0000008" / name))
        y = load_file(str(b / "checkpoints" / "step_0000008" / name))
        assert x.keys() == y.keys()
        for k in x:
            assert (x[k] == y[k]).all(), (name, k)  # bitwise
    ra, rb = _rows(a / "metrics.csv"), _rows(b / "metrics.csv")
    assert [r["step"] for r in rb] == [r["step"] for r in ra]
    assert [r["loss"] for r in rb] == [r["loss"] for r in ra]  # the same next-step losses, to the last digit
    if kind == "gerp":
        assert float(ra[-1]["lambda_act"]) == 1.0 and float(ra[2]["lambda_act"]) < 1.0


def test_an_existing_run_is_not_overwritten(tmp_path):
    with one_thread():
        Trainer("base", WRIST, tmp_path / "r", tiny_cfg(steps=2), progress=False).fit()
        with pytest.raises(FileExistsError, match="--resume"):
            Trainer("base", WRIST, tmp_path / "r", tiny_cfg(steps=2), progress=False)


def test_cli_trains_base_then_gerp_and_writes_its_artefacts(tmp_path):
    data = "synthetic:gate?episodes=4&length=16&size=16"
    common = ["--data", data, "--image-size", "16", "--steps", "6", "--batch-size", "8", "--channels", "8,16", "--head-channels", "8,16",
              "--hidden", "32", "--blocks", "1", "--workers", "1", "--threads", "1", "--log-every", "2", "--val-every", "3",
              "--no-progress"]
    for kind, extra in (("base", []), ("gerp", ["--base", str(tmp_path / "base")])):
        r = subprocess.run([sys.executable, "-m", "egoguide.cli.main", "train", kind, "--out", str(tmp_path / kind),
                            *common, *extra], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-3000:]
        assert "done: step 6" in r.stdout
        run = tmp_path / kind
        for f in ("final/config.json", "final/norm_stats.json", "final/model.safetensors", "final/ema.safetensors",
                  "checkpoints/latest", "metrics.csv", "loss_curve.png", "run.json"):
            assert (run / f).is_file(), f
        latest = run / "checkpoints" / (run / "checkpoints" / "latest").read_text().strip()
        assert (latest / "optimizer.safetensors").is_file() and (latest / "trainer_state.json").is_file()
        meta = json.loads((run / "final" / "config.json").read_text())
        assert meta["format"] == "egoguide-policy" and meta["kind"] == kind and meta["step"] == 6
        assert meta["config"]["data"]["chunk"] == 16 and meta["config"]["data"]["image_size"] == 16
        assert len(meta["split"]["val"]) == 1 and meta["fps"] == 20.0
        stats = json.loads((run / "final" / "norm_stats.json").read_text())
        assert set(stats["actions"]) >= {"mean", "std", "q01", "q99", "count"} and len(stats["actions"]["mean"]) == 10
        rows = _rows(run / "metrics.csv")
        assert [int(x["step"]) for x in rows] == [2, 3, 4, 6]
        assert [x["val_loss"] != "" for x in rows] == [False, True, False, True]
        assert open(run / "loss_curve.png", "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    gerp = load_file(str(tmp_path / "gerp" / "final" / "model.safetensors"))
    base = load_file(str(tmp_path / "base" / "final" / "ema.safetensors"))
    assert any(k.startswith("gate.") for k in gerp)
    for k, v in base.items():  # the frozen base inside GERP is the base's EMA weights, unchanged
        assert (gerp["base." + k] == v).all(), k


def test_cli_refuses_bad_input_clearly(tmp_path, capsys):
    import argparse

    from egoguide.workstation.policy.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "gerp", "--data", WRIST, "--out", str(tmp_path / "g"), "--steps", "2"])
    assert args.func(args) == 2 and "--base" in capsys.readouterr().err
    args = parser.parse_args(["train", "base", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "b")])
    assert args.func(args) == 2 and "no dataset" in capsys.readouterr().err
