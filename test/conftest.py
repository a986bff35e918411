"""Test isolation: every pytest worker gets its own ROS domain, discovery stays on localhost."""
import os
import random

import numpy as np
import pytest


def _domain_id() -> int:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    idx = int("".join(c for c in worker if c.isdigit()) or 0)
    base = (os.getppid() % 50) * 4  # the xdist controller: distinct between concurrent runs
    return (base + idx) % 200 + 10


os.environ["ROS_DOMAIN_ID"] = str(_domain_id())
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _seed_everything():
    random.seed(0)
    np.random.seed(0)
    try:
        import torch

        torch.manual_seed(0)
    except ImportError:  # pragma: no cover
        pass
    yield
