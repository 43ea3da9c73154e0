import os

from md_plugins.warp_runtime import _without_driver_notice


def test_only_the_no_driver_notice_is_dropped(capfd):
    with _without_driver_notice():
        os.write(
            2,
            b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution "
            b"will not be available.\nWarp CUDA error: something else\n",
        )
    assert capfd.readouterr().err == "Warp CUDA error: something else\n"


def test_stderr_is_restored_after_the_block(capfd):
    with _without_driver_notice():
        pass
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"
