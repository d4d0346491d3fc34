"""Course machinery: releasing student notebooks, check cells, grading. Kept out of avatarlib."""
import os


def fast_mode() -> bool:
    """True when ``AVATAR_FAST=1``: every notebook shrinks its training loops (CI runs this way)."""
    return os.environ.get("AVATAR_FAST", "0") not in ("", "0", "false", "False")
