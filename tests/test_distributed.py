"""Data-parallel MAPPO (rsl-rl's torchrun path): two processes on CPU over gloo average their gradients to exactly
what one process computes on the whole batch."""

import os
import socket

import torch
import torch.multiprocessing as mp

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
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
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
