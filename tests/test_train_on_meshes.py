"""examples/train_on_meshes.py in one process, quick: the loss falls on training and on held-out meshes."""
import importlib.util
from pathlib import Path

import pytest

# The example sets one torch thread (its --threads); the fixture restores the suite's setting.
pytestmark = pytest.mark.usefixtures("single_thread")


def test_train_on_meshes_example_quick(tmp_path):
    path = Path(__file__).resolve().parents[1] / "examples" / "train_on_meshes.py"
    spec = importlib.util.spec_from_file_location("train_on_meshes", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    history = example.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "train_on_meshes.png").stat().st_size > 0
    assert history["train"][-1] < 0.3 * history["train"][0]
    assert history["held out"][-1] < 0.3 * history["held out"][0]
