"""Test-session settings and fixtures shared by every test file."""

import pytest
import torch

# The models here are small: with several intra-op threads, a loaded 2-core machine spends most of
# a forward pass synchronising (a 128-wide attention layer measured 40 ms/step with 2 threads under
# load, 2 ms with 1). One thread keeps the suite fast and its timings steady.
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def handover_env(request):
    """One robosuite handover environment per test module, of the module's ``HANDOVER_HORIZON`` steps (default 30).

    Skips the module's tests where robosuite is not installed.
    """
    pytest.importorskip("robosuite")
    import logging

    from wtfg.tasks.handover.env import EnvConfig, HandoverEnv

    logging.getLogger("robosuite").setLevel(logging.ERROR)
    e = HandoverEnv(EnvConfig(horizon=getattr(request.module, "HANDOVER_HORIZON", 30)))
    yield e
    e.close()
