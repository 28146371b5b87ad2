"""Multi-process training (torchrun, DistributedDataParallel) on the CPU with gloo: two processes
taking half of each batch of 16 train the same network as one process with batch 16 (same seed,
same data order), with only rank 0 validating, checkpointing and logging, and a resumed torchrun
run continuing exactly.

The comparison runs in float64 (``--dtype float64``) with SGD. In float32 the first step's
gradients of 2 × 8 and 1 × 16 already differ by ~2e-4 (relative; float32's own error against
float64 is ~1.5 % on this network, in float64 the two differ by 4e-15), and Adam makes the
trajectory chaotic (in float64, a 1e-12 change of one initial weight moves weights by ~1e-2
within 14 steps; 2 × 8 and 1 × 16 agree to 5e-12 for the first 4 steps, then part the same way),
so only SGD in float64 gives a trajectory a tolerance can pin down over an epoch end and a resume
(measured: 5e-9 of the weights' scale; the test allows 1e-6)."""
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests.test_train import TINY_NETWORK, tiny_data  # noqa: F401  (the fixture: a 600-vertex set of 8 × 24 frames)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)

# every part of the training step that could differ between 2 × 8 and 1 × 16: reparameterisation
# noise, encode_other_frame draws, the GAN (D step), the latent classifier (C step), the inside
# penalty, gradient clipping, SGD momentum and weight decay, the lr schedule across the epoch end
CONFIG = TINY_NETWORK + """enc_input_scale = 100.0
dec_output_scale = 0.01
output_mask = "outfit"
[loss]
gan = 0.1
adv = 0.1
inside = 1.0
unit = "mm"
[optim]
optimizer = "sgd"
lr = 3e-3
momentum = 0.9
weight_decay = 1e-3
d_lr_scale = 1.0
warmup_epochs = 0
warmup_step = 0.0
decay = 0.9
epochs = 2
batch_size = 16
seed = 1
grad_clip = 1.0
encode_other_frame = 0.5
patience = 5
"""

STEPS, STOP = 14, 6  # one epoch is 192 // 16 = 12 steps: the resumed run crosses the epoch end


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("WORLD_SIZE", None)
    return env


TORCHRUN = [os.path.join(BIN, "torchrun"), "--standalone", "--nproc_per_node", "2"]


def _descendants(pid):
    """The pids of a process's children, grandchildren, ... (Linux /proc)."""
    kids = {}
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{d}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _run(args, timeout=180):
    """(returncode, stdout, stderr) of a command; where it overruns, it and every process it started
    are killed (torchrun's workers run in sessions of their own and would outlive it)."""
    p = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        for pid in [p.pid, *_descendants(p.pid)]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        out, err = p.communicate()
        pytest.fail(f"{' '.join(args[:6])} ... ran past {timeout} s:\n{out[-2000:]}{err[-2000:]}")
    return p.returncode, out, err


def _train(cmd, data, cfg, run, *extra):
    args = [*cmd, "-m", "capenet.train", "--config", str(cfg), "--data", str(data), "--run-dir", str(run),
            "--dtype", "float64", "--threads", "1", "--log-every", "2", "--ckpt-every", "5", *extra]
    rc, out, err = _run(args)
    assert rc == 0, out[-3000:] + err[-3000:]
    return out


def torchrun(*args):
    return _train(TORCHRUN, *args)


def single(*args):
    return _train([sys.executable], *args)


def _rows(run):
    return [json.loads(line) for line in open(run / "metrics.jsonl")]


def _initial_weights(data, cfg, tmp):
    """The weights a run starts from (what setup builds from the seed)."""
    import argparse

    from capenet.train import setup

    args = argparse.Namespace(config=str(cfg), data=str(data), run=str(tmp), model="cape", device="cpu",
                              threads=0, epochs=0, dtype="float64")
    state = np.random.get_state()
    with torch.random.fork_rng():
        r = setup(args)
    np.random.set_state(state)
    return {k: v.clone() for k, v in r.model.state_dict().items()}


def _close(a, b):
    """Largest difference of two tensors relative to b's scale (at least 1e-3)."""
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-3)).item()


def test_two_processes_train_as_one_with_the_whole_batch(tiny_data, tmp_path):  # noqa: F811
    data, _ = tiny_data
    cfg = tmp_path / "ddp.toml"
    cfg.write_text(CONFIG)
    two, one = tmp_path / "two", tmp_path / "one"
    # two processes: stopped mid-epoch, then resumed past the epoch end
    out = torchrun(data, cfg, two, "--max-steps", str(STOP))
    assert "2 processes (cpu, gloo): batch 16 = 2 × 8" in out
    assert out.count("val per-vertex error") == 1  # rank 0 alone validates (and prints)
    st = torch.load(two / "last.pt", weights_only=False)
    assert st["progress"]["global_step"] == STOP and st["meta"]["provenance"]["training"]["world_size"] == 2
    out = torchrun(data, cfg, two, "--resume", "--max-steps", str(STEPS))
    assert f"resumed {two / 'last.pt'}: epoch 0, step {STOP}" in out and out.count("val per-vertex error") == 2
    # one process, the whole batch, no stop
    single(data, cfg, one, "--max-steps", str(STEPS))

    a = torch.load(two / "last.pt", weights_only=False)
    b = torch.load(one / "last.pt", weights_only=False)
    assert a["progress"]["global_step"] == b["progress"]["global_step"] == STEPS
    assert (a["progress"]["epoch"], a["progress"]["step"]) == (b["progress"]["epoch"], b["progress"]["step"]) == (1, 2)
    init = _initial_weights(data, cfg, tmp_path / "init")
    moved = {}
    for k, w in b["model"].items():
        if w.is_floating_point():
            assert _close(a["model"][k], w) < 1e-6, (k, _close(a["model"][k], w))
            group = k.split(".")[0]
            moved[group] = max(moved.get(group, 0.0), (w - init[k]).abs().max().item())
    # all four networks trained (so the comparison can fail): encoder and decoder (G step),
    # discriminator (D step), latent classifier (C step)
    assert {g: moved[g] > 1e-4 for g in ("encoder", "decoder", "discriminator", "latent_classifier")} == dict.fromkeys(
        ("encoder", "decoder", "discriminator", "latent_classifier"), True), moved
    for key in ("opt_g", "opt_d", "opt_c"):  # the momentum of every optimiser too
        sa, sb = a[key]["state"], b[key]["state"]
        assert sa.keys() == sb.keys() and sb
        assert max(_close(sa[i]["momentum_buffer"], sb[i]["momentum_buffer"]) for i in sb) < 1e-6, key
    assert torch.equal(a["rng"], b["rng"])

    # rank 0 alone logs: each training row once, with the whole batch's losses (both ranks')
    ra, rb = _rows(two), _rows(one)
    ta, tb = [r for r in ra if r["kind"] == "train"], [r for r in rb if r["kind"] == "train"]
    assert [r["step"] for r in ta] == [r["step"] for r in tb] == list(range(2, STEPS + 1, 2))
    for x, y in zip(ta, tb):
        assert x.keys() == y.keys() and all(abs(x[k] - y[k]) <= 1e-6 * abs(y[k]) + 1e-12 for k in y if k != "kind"), (x, y)
    # validations: at the first stop, the epoch end and the last stop (one process: the latter two)
    assert [round(r["epoch"], 3) for r in ra if r["kind"] == "val"] == [0.5, 1.0, round(STEPS / 12, 3)]
    va = {round(r["epoch"], 3): r for r in ra if r["kind"] == "val"}
    for r in (r for r in rb if r["kind"] == "val"):
        assert abs(va[round(r["epoch"], 3)]["ae_mean_mm"] - r["ae_mean_mm"]) < 1e-6
    assert (two / "best.pt").is_file() and sorted(os.listdir(two)) == sorted(os.listdir(one))


def test_a_batch_that_does_not_split_over_the_processes_is_refused(tiny_data, tmp_path, monkeypatch):  # noqa: F811
    """batch_size is the global batch: one that N processes cannot share equally stops the run
    before anything is written (here the process group is faked: 2 processes)."""
    import capenet.train as train_mod

    data, _ = tiny_data
    cfg = tmp_path / "odd.toml"
    cfg.write_text(CONFIG.replace("batch_size = 16", "batch_size = 15"))
    monkeypatch.setattr(train_mod, "dist_setup", lambda device: (0, 2))
    with pytest.raises(SystemExit, match="optim.batch_size 15 .the global batch. does not split evenly over 2 processes"):
        train_mod.main(["--config", str(cfg), "--data", str(data), "--run-dir", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()


def test_early_stopping_stops_every_rank(tiny_data, tmp_path):  # noqa: F811
    """Rank 0 alone validates, but every rank takes its count of validations without improvement:
    with lr 0 the second validation is no better, and with patience 1 all ranks stop there
    together (a rank that went on would wait for the others forever)."""
    data, _ = tiny_data
    cfg = tmp_path / "stop.toml"
    cfg.write_text(CONFIG.replace("lr = 3e-3", "lr = 0.0").replace("patience = 5", "patience = 1")
                   .replace("epochs = 2", "epochs = 4").replace("batch_size = 16", "batch_size = 64"))
    rc, out, err = _run([*TORCHRUN, "-m", "capenet.train", "--config", str(cfg), "--data", str(data),
                         "--run-dir", str(tmp_path / "run"), "--threads", "1"], timeout=120)
    assert rc == 0, out[-3000:] + err[-3000:]
    assert "early stop: 1 validations without improvement" in out
    st = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert st["progress"]["epoch"] == 2 and st["progress"]["stale"] == 1
