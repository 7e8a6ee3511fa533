"""The dataset schema lives in follower.dataset, below both sim and learn. This name is kept only for
follower/commands/sim.py, which another branch is changing (tests/test_architecture.py lets nothing
else import it); delete it when that file imports follower.dataset."""

from follower.dataset import DatasetError  # noqa: F401
