"""The camera package imports its modules on first use: a process that needs only the video feedback's
config (the remote side) does not import the renderer and its kernels at start."""

import subprocess
import sys

import pytest

import dualtwin.camera


def test_the_video_feedback_config_comes_without_the_renderer():
    probe = "import sys, dualtwin.camera.video_feedback; print('dualtwin.twin.render' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "False"


def test_every_name_the_package_lists_is_there_and_others_are_not():
    for name in dualtwin.camera.__all__:
        assert getattr(dualtwin.camera, name).__name__ == name
    with pytest.raises(AttributeError, match="has no attribute 'NoSuchCamera'"):
        dualtwin.camera.NoSuchCamera  # noqa: B018
