"""Host synchronisations that torch reports while a function runs on CUDA (`torch.cuda.set_sync_debug_mode`); the
benchmarks use it to count the syncs of an env step or a PPO update. Warp's own syncs are not seen."""

import warnings

import torch


def count_host_syncs(fn) -> int:
    """Run `fn()` once with torch's sync debug mode on; return the number of host synchronisations it reported."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode(0)
    return sum("synchroniz" in str(w.message) for w in caught)
