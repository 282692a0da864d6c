"""Shared pytest fixtures. Area-specific helpers live in tests/_<area>.py modules."""
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("A2SI_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (real 7-Scenes / RGB-D v2 samples); skips, saying why, where absent."""
    if not (SHARED_DATA / "7scenes").is_dir():
        pytest.skip(f"real sample data not found at {SHARED_DATA} (set A2SI_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module's tests (``pytestmark = pytest.mark.usefixtures(...)``):
    on the shared 2-core machine, two threads per process oversubscribe."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
