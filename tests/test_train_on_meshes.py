"""examples/train_on_meshes.py in one process, quick: the loss falls on training and on held-out meshes."""
import pytest

from helpers import load_script

# The example sets one torch thread (its --threads); the fixture restores the suite's setting.
pytestmark = pytest.mark.usefixtures("single_thread")


def test_train_on_meshes_example_quick(tmp_path):
    example = load_script("examples/train_on_meshes.py")
    history = example.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "train_on_meshes.png").stat().st_size > 0
    assert history["train"][-1] < 0.3 * history["train"][0]
    assert history["held out"][-1] < 0.3 * history["held out"][0]
