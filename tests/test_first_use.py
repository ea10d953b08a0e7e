"""What a user meets first: a saved checkpoint others can read, and LIBERO imported without
robosuite's advice about its macro file in every process."""

import os
import stat
import subprocess
import sys

import pytest
from helpers import small_model


def test_saved_weights_get_the_mode_of_the_other_files(tmp_path):
    umask = os.umask(0o022)
    try:
        small_model().save_pretrained(tmp_path / "model")
    finally:
        os.umask(umask)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in (tmp_path / "model").iterdir()}
    assert modes["model.safetensors"] == modes["config.json"] == 0o644, modes


def test_importing_libero_prints_no_macro_advice():
    pytest.importorskip("libero.libero", reason="needs the sim extra")
    code = "from fourdvla.sim.env import _libero; _libero()"
    # -W default shows the deprecation warnings a plain run hides, as pytest does.
    done = subprocess.run(
        [sys.executable, "-W", "default", "-c", code], capture_output=True, text=True, check=True
    )
    assert "macro" not in done.stderr + done.stdout, done.stderr
