"""vcan_setup.sh: its messages here (no CAN in this kernel), and its work where vcan exists."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from drivers.canbus import kernel_has_socketcan, network_interface_is_up

SCRIPT = Path(__file__).resolve().parents[2] / "vcan_setup.sh"


def vcan_setup(*arguments: str, as_user: int | None = None) -> subprocess.CompletedProcess[str]:
    command = [str(SCRIPT), *arguments]
    if as_user is not None:
        command = ["setpriv", f"--reuid={as_user}", f"--regid={as_user}", "--clear-groups", *command]
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(kernel_has_socketcan(), reason="this kernel has CAN")
def test_on_a_kernel_without_can_it_says_so_and_exits_non_zero() -> None:
    result = vcan_setup()
    assert result.returncode == 3, result
    assert "this kernel" in result.stderr and "has no CAN support" in result.stderr
    assert "CONFIG_CAN" in result.stderr and "tools/vcan-vm" in result.stderr
    assert result.stdout == ""


@pytest.mark.parametrize(
    ("arguments", "words"),
    [
        (["vcan 0"], "'vcan 0' is not a valid interface name"),
        (["a" * 16], "is not a valid interface name"),
        (["--up"], "unknown option '--up'"),
    ],
)
def test_bad_arguments_are_named_before_anything_is_checked(arguments, words) -> None:
    result = vcan_setup(*arguments)
    assert result.returncode == 2, result
    assert words in result.stderr


def test_help_shows_the_usage() -> None:
    result = vcan_setup("--help")
    assert result.returncode == 0 and "usage: vcan_setup.sh [--down] [NAME...]" in result.stdout


@pytest.mark.vcan
def test_up_is_idempotent_and_down_removes_once() -> None:
    try:
        for _ in range(2):
            result = vcan_setup("vcan3", "vcan4")
            assert result.returncode == 0, result
            assert result.stdout.splitlines() == ["vcan3: up", "vcan4: up"]
        assert network_interface_is_up("vcan3") and network_interface_is_up("vcan4")
    finally:
        removed = vcan_setup("--down", "vcan3", "vcan4")
    assert removed.returncode == 0 and removed.stdout.splitlines() == ["vcan3: removed", "vcan4: removed"]
    again = vcan_setup("--down", "vcan3")
    assert again.returncode == 0 and again.stdout.strip() == "vcan3: not present"
    assert network_interface_is_up("vcan3") is None


@pytest.mark.vcan
def test_an_interface_that_is_not_vcan_is_left_alone() -> None:
    result = vcan_setup("--down", "lo")
    assert result.returncode == 6 and "lo exists but is not a vcan interface" in result.stderr
    assert network_interface_is_up("lo")


@pytest.mark.vcan
@pytest.mark.skipif(shutil.which("setpriv") is None, reason="needs setpriv (util-linux)")
def test_without_root_it_says_not_root() -> None:
    result = vcan_setup("vcan5", as_user=65534)
    assert result.returncode == 5, result
    assert "not root" in result.stderr and "sudo ./vcan_setup.sh vcan5" in result.stderr
