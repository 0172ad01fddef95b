"""Data-parallel MAPPO (rsl-rl's torchrun path): two processes on CPU over gloo average their gradients to exactly
what one process computes on the whole batch."""

import os
from pathlib import Path

import torch
import torch.multiprocessing as mp
from conftest import load_benchmark

from conquer_rl.mappo import ConquerRunner, MappoConfig, train_cfg

B = 32


def _runner():
    from test_policy import SyntheticVecEnv  # noqa: E402  (tests/ is on sys.path under pytest)

    torch.manual_seed(0)
    env = SyntheticVecEnv(2, worlds=B // 2)
    return ConquerRunner(env, train_cfg("go2", env.layout, "base", MappoConfig(num_steps_per_env=4)), None, "cpu"), env


def _grads(runner, env, rows):
    actor = runner.alg.actor
    actor.eval()
    x = env.get_observations()["policy"][rows]
    actor.zero_grad()
    actor.mlp(x).pow(2).mean().backward()


def _worker(rank, port, out):
    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    import sys

    sys.path.insert(0, os.path.dirname(__file__))
    runner, env = _runner()
    assert runner.is_distributed and runner.gpu_world_size == 2
    half = B // 2
    _grads(runner, env, slice(rank * half, (rank + 1) * half))
    runner.alg.reduce_parameters()
    if rank == 0:
        torch.save({n: p.grad.clone() for n, p in runner.alg.actor.named_parameters() if p.grad is not None}, out)
    torch.distributed.destroy_process_group()


def test_two_process_gradients_equal_one_process(tmp_path):
    port = load_benchmark("train_scaling").free_port()
    out = str(tmp_path / "grads.pt")
    mp.spawn(_worker, args=(port, out), nprocs=2, join=True)
    reduced = torch.load(out, weights_only=True)
    runner, env = _runner()
    assert not runner.is_distributed
    _grads(runner, env, slice(0, B))
    single = {n: p.grad for n, p in runner.alg.actor.named_parameters() if p.grad is not None}
    assert set(reduced) == set(single) and len(single) > 10
    for n in single:
        assert torch.allclose(reduced[n], single[n], atol=1e-6, rtol=1e-5), n


def test_steady_rate_leaves_out_the_first_chunk():
    """The first chunk holds compilation and warm-up: 2 chunks of 10 iterations at 100 and 300 env-steps/s (1,000
    env steps each) give 300; one chunk is its own rate."""
    mod = load_benchmark("train_scaling")
    chunks = [{"iterations": [0, 10], "env_steps_per_s": 100.0}, {"iterations": [10, 20], "env_steps_per_s": 300.0},
              {"iterations": [20, 30], "env_steps_per_s": 150.0}]
    summary = {"iterations": 30, "env_steps": 3000, "chunks": chunks}
    assert abs(mod.steady_rate(summary) - 2000 / (1000 / 300 + 1000 / 150)) < 1e-9
    assert mod.steady_rate({**summary, "chunks": chunks[:1]}) == 100.0


def test_train_scaling_runs_conquer_train_data_parallel_over_gloo(tmp_path):
    """`benchmarks/train_scaling.py` on CPU: `conquer train` under torchrun with 1 and 2 processes (gloo), the same
    worlds per process and the same total sample budget (2 processes: half the iterations), SR curves at the same env
    steps, efficiency against the 1-process rate; a count the host cannot run (4 on 2 cores) is recorded as not run."""
    import json
    import subprocess
    import sys

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "train_scaling.py"
    out = tmp_path / "scaling"
    done = subprocess.run([sys.executable, str(path), "--task", "1d-cube-flat-point-mini", "--gpus", "1", "2",
                           str(max(4, (os.cpu_count() or 1) + 1)), "--iterations", "4", "--eval-every", "4",
                           "--eval-episodes", "4", "--num-envs", "8", "--device", "cpu", "--out", str(out)],
                          capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, f"exit {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-6000:]}"
    rec = json.loads((out / "scaling.json").read_text())
    one, two = rec["results"]
    assert (one["gpus"], two["gpus"]) == (1, 2) and one["efficiency"] == 1.0
    assert (one["iterations"], two["iterations"]) == (4, 2) and one["env_steps"] == two["env_steps"] == 4 * 48 * 8
    assert (one["worlds_per_gpu"], two["worlds"]) == (8, 16)
    assert two["efficiency"] == two["env_steps_per_s"] / (2 * one["env_steps_per_s"]) > 0
    assert [p["env_steps"] for p in one["sr_curve"]] == [p["env_steps"] for p in two["sr_curve"]] == [1536]
    assert rec["not_run"][0]["gpus"] > (os.cpu_count() or 1) and rec["card"].startswith("cpu")
    assert json.loads((out / "runs" / "gpus-2" / "summary.json").read_text())["gpus"] == 2


_EARLY_EXIT_RANK = """
import time, torch, torch.distributed as dist
from conquer_rl.train import _leave_process_group
dist.init_process_group("gloo")
x = torch.ones(1000)
for _ in range(20):
    dist.all_reduce(x)
if dist.get_rank() == 0:  # rank 0 still busy (in `train`: evaluating and saving) while rank 1 is done
    time.sleep(1.0)
_leave_process_group(dist.get_world_size())
assert not dist.is_initialized()
"""


def test_ranks_that_end_apart_leave_the_process_group_cleanly(tmp_path):
    """A gloo rank that exits while another still works, with its process group alive, aborts ("terminate called
    without an active exception", exit -6) in about 5 of 12 such 2-rank runs on this 2-core machine (stop 56, this
    script without `_leave_process_group`). `train` ends with it: each rank leaves the group, and 3 runs exit 0."""
    import subprocess
    import sys

    script = tmp_path / "early_exit.py"
    script.write_text(_EARLY_EXIT_RANK)
    free_port = load_benchmark("train_scaling").free_port
    for i in range(3):
        done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
                               "--master-addr", "127.0.0.1", "--master-port", str(free_port()), str(script)],
                              capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert done.returncode == 0, f"run {i}: exit {done.returncode}\n{done.stderr[-3000:]}"
