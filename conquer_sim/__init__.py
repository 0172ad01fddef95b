import os


def quiet_warp() -> None:
    """Silence Warp's banner and per-module load lines, keeping its warnings (Warp 1.19 ignores `wp.config.quiet`;
    its `log_level` decides), unless CONQUER_VERBOSE is set. Never makes Warp more verbose than it is set."""
    if os.environ.get("CONQUER_VERBOSE"):
        return
    import warp as wp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
