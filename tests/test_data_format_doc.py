"""The example of docs/data-format.md that writes episodes from your own arrays runs as shown."""

import re
from pathlib import Path

import numpy as np

from fourdvla.data import EpisodeStore

DOC = Path(__file__).resolve().parents[1] / "docs" / "data-format.md"


def example(heading: str) -> str:
    """The first Python block of the section under ``heading``."""
    section = DOC.read_text().split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)


def test_the_episode_writing_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = example("Writing episodes from your own arrays")
    for _ in range(2):  # run again, it skips what it wrote
        namespace = {}
        exec(compile(code, str(DOC), "exec"), namespace)
    store = EpisodeStore(tmp_path / "outputs" / "my_episodes")
    assert store.names() == ["episode_000000"]
    with store.open("episode_000000") as reader:
        episode = reader.load()
    written = namespace["episode"]
    np.testing.assert_array_equal(episode.actions, written.actions)
    np.testing.assert_allclose(
        episode.cameras["front"]["depth"], written.cameras["front"]["depth"], atol=5e-4
    )
    assert episode.metadata["action_rotation"] == "rotvec"
