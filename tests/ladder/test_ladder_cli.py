"""The ``ladder`` command as a user runs it: a subprocess, its output and exit code."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def ladder(*arguments: str, cwd: Path = REPO, **kwargs) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ladder", *arguments],
        cwd=cwd, capture_output=True, text=True, timeout=60, **kwargs,
    )


PLUGIN = textwrap.dedent(
    """
    import sys, threading
    from ladder import CartDefinition, LadderLogic, use_ladder_logic, upper_io

    class Cart(CartDefinition):
        speed = upper_io(0.0)

        def init(self):
            if self.config.get("fail") == "driver_error":
                from drivers.base import DriveNotFoundError
                raise DriveNotFoundError("drive 'left' (node 1) sent no boot-up")
            if self.config.get("fail") == "own_expected_error":
                class BusMissing(Exception):
                    expected_failure = True  # the mark ladder.errors.is_expected_failure reads
                raise BusMissing("drive 'left' (node 1) sent no boot-up")
            if self.config.get("fail"):
                raise RuntimeError("drive bus missing")
            print("READY", flush=True)

        def shutdown(self):
            with open(self.config["marker"], "w") as marker:
                marker.write("shutdown once")

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["Cart"]):
            def operation(self, iteration):
                if iteration == 1:
                    print("TICKING", flush=True)
    """
)


@pytest.fixture
def plugin(tmp_path: Path) -> Path:
    path = tmp_path / "plugin_cart.py"
    path.write_text(PLUGIN)
    return path


def write_config(tmp_path: Path, **values) -> Path:
    path = tmp_path / "cart.toml"
    path.write_text("".join(f"{key} = {json.dumps(value)}\n" for key, value in values.items()))
    return path


def test_sigterm_stops_the_loops_and_calls_shutdown(plugin: Path, tmp_path: Path):
    marker = tmp_path / "marker"
    config = write_config(tmp_path, marker=str(marker))
    process = subprocess.Popen(
        [sys.executable, "-m", "ladder", "run", f"{plugin}:Cart", "--config", str(config)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert process.stdout.readline().strip() == "READY"
        assert process.stdout.readline().strip() == "TICKING"  # the loops run (init() returned)
        process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=20)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert marker.read_text() == "shutdown once"
    assert "SIGTERM received" in stderr
    assert "Control:" in stdout and "state stopped" in stdout


def test_init_failure_exits_non_zero_with_the_reason(plugin: Path, tmp_path: Path):
    marker = tmp_path / "marker"
    config = write_config(tmp_path, marker=str(marker), fail=True)
    result = ladder("run", f"{plugin}:Cart", "--config", str(config), "--duration", "5")
    assert result.returncode == 1
    assert "init() failed: drive bus missing" in result.stderr
    assert marker.read_text() == "shutdown once"  # shutdown still called after a failed init
    # an unexpected failure is a bug: its traceback is logged; the last line says what failed
    assert "Traceback" in result.stderr and "RuntimeError: drive bus missing" in result.stderr
    assert result.stderr.splitlines()[-1] == "ladder: cart Cart: init() failed: drive bus missing"
    assert " ticks every " not in result.stdout  # no summary for loops that never ran


@pytest.mark.parametrize("fail", ["driver_error", "own_expected_error"])
def test_an_expected_init_failure_is_one_line_without_traceback_or_summary(plugin: Path, tmp_path: Path, fail: str):
    marker = tmp_path / "marker"
    config = write_config(tmp_path, marker=str(marker), fail=fail)
    result = ladder("run", f"{plugin}:Cart", "--config", str(config), "--duration", "5")
    print(result.stderr)
    assert result.returncode == 1, result.stderr  # systemd retries: the drive may answer later
    failures = [line for line in result.stderr.splitlines() if "init() failed" in line]
    assert failures == ["ladder: cart Cart: init() failed: drive 'left' (node 1) sent no boot-up"]
    assert "Traceback" not in result.stderr
    assert result.stdout == "", "no summary lines for loops that never ran"
    assert marker.read_text() == "shutdown once"

    verbose = ladder("--verbose", "run", f"{plugin}:Cart", "--config", str(config), "--duration", "5")
    assert verbose.returncode == 1
    assert "Traceback" in verbose.stderr and "sent no boot-up" in verbose.stderr.split("Traceback")[1]


def test_run_without_a_config_exits_2_saying_to_pass_one(plugin: Path):
    result = ladder("run", f"{plugin}:Cart")
    assert result.returncode == 2, result.stderr
    assert result.stderr == (
        "ladder: run needs --config FILE (the deployment config); for simulated drives use ladder bench\n"
    )
    assert "READY" not in result.stdout  # init() never ran


@pytest.mark.parametrize("command", [["check"], ["bench", "--no-dashboard", "--duration", "1"],
                                     ["run", "--config", "cart.toml"]], ids=lambda command: command[0])
def test_an_unknown_cart_name_lists_the_known_ones_and_suggests_the_closest(command: list[str]):
    result = ladder(command[0], "diff_drvie", *command[1:])
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith(
        "ladder: cart 'diff_drvie': no cart of that name (known: diff_drive, modbus_steer, modbus_vfd, serial_drive; "
    ), result.stderr
    assert result.stderr.rstrip().endswith("did you mean 'diff_drive'?")
    assert "No module named" not in result.stderr

    far = ladder(command[0], "forklift", *command[1:])
    assert far.returncode == 2 and "no cart of that name" in far.stderr and "did you mean" not in far.stderr


# --- a plugin given as path/to/file.py:Class --------------------------------------------------------

HELPER_CART = textwrap.dedent(
    """
    from ladder import CartDefinition, LadderLogic, use_ladder_logic, lower_io
    from wheel_helpers import GEAR_RATIO  # a module beside this file

    class HelperCart(CartDefinition):
        ratio = lower_io(0.0)

        @classmethod
        def check_config(cls, config, source):
            if config.get("gear_ratio") != GEAR_RATIO:
                raise ValueError(f"{source}: gear_ratio: must be {GEAR_RATIO}, got {config.get('gear_ratio')!r}")

        def init(self):
            self.ratio = float(GEAR_RATIO)

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["HelperCart"]):
            def operation(self, iteration):
                pass
    """
)


def test_a_path_plugin_imports_the_modules_beside_it_and_uses_its_configs_folder(tmp_path: Path):
    folder = tmp_path / "my_carts"
    (folder / "configs").mkdir(parents=True)
    (folder / "wheel_helpers.py").write_text("GEAR_RATIO = 12\n")
    (folder / "helper_cart.py").write_text(HELPER_CART)
    bench_config = folder / "configs" / "helper_cart.bench.toml"
    bench_config.write_text("gear_ratio = 12\n")
    elsewhere = tmp_path / "elsewhere"  # neither the plugin's folder nor the repository
    elsewhere.mkdir()
    target = f"{folder / 'helper_cart.py'}:HelperCart"

    check = ladder("check", target, cwd=elsewhere)
    assert check.returncode == 0, check.stderr
    assert f"config {bench_config}: ok" in check.stdout and check.stdout.splitlines()[-1] == "ok"

    summary = tmp_path / "summary.json"
    bench = ladder("bench", target, "--duration", "1", "--no-dashboard", "--summary-json", str(summary),
                   cwd=elsewhere)
    assert bench.returncode == 0, bench.stderr
    ran = json.loads(summary.read_text())
    assert ran["config"] == str(bench_config) and ran["fields"]["ratio"] == 12.0

    bench_config.write_text("gear_ratio = 10\n")
    refused = ladder("check", target, cwd=elsewhere)
    assert refused.returncode == 2
    assert f"ladder: {bench_config}: gear_ratio: must be 12, got 10" in refused.stderr


def test_check_with_no_config_found_says_so_instead_of_ok(plugin: Path):
    result = ladder("check", f"{plugin}:Cart")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert (f"no config found for {plugin}:Cart (looked for {plugin.parent}/configs/plugin_cart.*.toml); "
            "pass --config FILE to validate one") in lines
    assert lines[-1] == "ok: the cart loads; no config checked" and "ok" not in lines


def test_duration_and_status(plugin: Path, tmp_path: Path):
    config = write_config(tmp_path, marker=str(tmp_path / "marker"))
    result = ladder("run", f"{plugin}:Cart", "--config", str(config), "--duration", "1.5", "--status")
    assert result.returncode == 0, result.stderr
    # not a terminal: the status is a line a second
    assert re.search(r"^t=\d+s Control \d+\.\dHz p99 \d+\.\dms ovr \d+ rst 0$", result.stdout, re.M), result.stdout


def test_journald_log_format_prefixes_priorities(plugin: Path, tmp_path: Path):
    config = write_config(tmp_path, marker=str(tmp_path / "marker"), fail=True)
    result = ladder("--log-format", "journald", "run", f"{plugin}:Cart", "--config", str(config))
    assert result.returncode == 1
    assert "<3>ladder.host: cart Cart: init() failed: drive bus missing" in result.stderr
    assert "<6>ladder.host" in result.stderr


def test_check_lists_loops_and_fields(plugin: Path):
    result = ladder("check", f"{plugin}:Cart")
    assert result.returncode == 0, result.stderr
    assert "loop Control: every 20 ms" in result.stdout and "upper_io speed = 0.0" in result.stdout


def test_check_on_a_broken_plugin_names_the_problem(tmp_path: Path):
    broken = tmp_path / "broken_cart.py"
    broken.write_text(
        textwrap.dedent(
            """
            from ladder import CartDefinition, LadderLogic, use_ladder_logic

            class Cart(CartDefinition):
                @use_ladder_logic(interval_ms=-20)
                class Control(LadderLogic["Cart"]):
                    def operation(self, iteration):
                        pass
            """
        )
    )
    result = ladder("check", f"{broken}:Cart")
    assert result.returncode == 2
    assert "cart Cart, loop Control: use_ladder_logic parameter 'interval_ms'" in result.stderr
    assert "-20" in result.stderr


@pytest.mark.parametrize(
    "target, message",
    [
        ("no_such_module:Cart", "cannot import 'no_such_module'"),
        ("carts.example:NoSuchCart", "has no 'NoSuchCart'"),
        ("/nonexistent/cart.py:Cart", "no such file"),
    ],
)
def test_bad_targets(target: str, message: str):
    result = ladder("check", target)
    assert result.returncode == 2 and message in result.stderr


def test_bad_config_file(plugin: Path, tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text("speed = = 1\n")
    result = ladder("run", f"{plugin}:Cart", "--config", str(bad))
    assert result.returncode == 2 and "not valid TOML" in result.stderr and str(bad) in result.stderr


def test_bench_runs_the_example_cart_for_a_duration():
    result = ladder("bench", "--duration", "2.5", "--no-dashboard")
    assert result.returncode == 0, result.stderr
    summary = {line.split(":")[0]: line for line in result.stdout.splitlines() if " ticks every " in line}
    assert set(summary) == {"Control", "Battery", "Diagnostics"}
    ticks = {name: int(line.split()[1]) for name, line in summary.items()}
    assert 110 <= ticks["Control"] <= 130 and 11 <= ticks["Battery"] <= 14
    assert all("restarts 0" in line for line in summary.values())


# --- a plugin that raises something unexpected or calls sys.exit() --------------------------------

MISBEHAVING_PLUGIN = textwrap.dedent(
    """
    import sys
    from ladder import CartDefinition, LadderLogic, use_ladder_logic

    if "{at}" == "import":
        sys.exit(3)

    class Cart(CartDefinition):
        @classmethod
        def check_config(cls, config, source):
            if "{at}" == "check_config":
                raise RuntimeError("the checker has a bug")
            if "{at}" == "check_config_exit":
                sys.exit(4)
            if "{at}" == "check_config_value":
                raise ValueError(f"{{source}}: speed: must be positive")

        def init(self):
            if "{at}" == "init":
                sys.exit(0)
            if "{at}" == "init_interrupt":
                raise KeyboardInterrupt

        def shutdown(self):
            with open(self.config["marker"], "w") as marker:
                marker.write("shutdown once")

        @use_ladder_logic(interval_ms=20)
        class Control(LadderLogic["Cart"]):
            def operation(self, iteration):
                pass
    """
)


def misbehaving(tmp_path: Path, at: str) -> tuple[Path, Path, Path]:
    """(plugin, config, marker) for a plugin misbehaving at ``at``."""
    plugin = tmp_path / "misbehaving_cart.py"
    plugin.write_text(MISBEHAVING_PLUGIN.format(at=at))
    marker = tmp_path / "marker"
    return plugin, write_config(tmp_path, marker=str(marker)), marker


@pytest.mark.parametrize("command", ["run", "check"])
def test_check_config_raising_anything_exits_2_naming_the_cart(tmp_path: Path, command: str):
    plugin, config, marker = misbehaving(tmp_path, "check_config")
    result = ladder(command, f"{plugin}:Cart", "--config", str(config))
    assert result.returncode == 2, result
    assert "ladder: cart Cart: check_config failed: RuntimeError: the checker has a bug" in result.stderr
    assert "Traceback" not in result.stderr and not marker.exists()


def test_check_config_calling_sys_exit_is_a_plugin_error(tmp_path: Path):
    plugin, config, _marker = misbehaving(tmp_path, "check_config_exit")
    result = ladder("run", f"{plugin}:Cart", "--config", str(config))
    assert result.returncode == 2, result
    assert "ladder: cart Cart: check_config failed: SystemExit: 4" in result.stderr


def test_a_config_error_from_check_config_keeps_its_own_message(tmp_path: Path):
    plugin, config, _marker = misbehaving(tmp_path, "check_config_value")
    result = ladder("run", f"{plugin}:Cart", "--config", str(config))
    assert result.returncode == 2, result
    assert f"ladder: {config}: speed: must be positive" in result.stderr


@pytest.mark.parametrize("command", ["run", "check"])
def test_sys_exit_at_plugin_import_is_a_plugin_error_not_its_exit_code(tmp_path: Path, command: str):
    plugin, config, _marker = misbehaving(tmp_path, "import")
    result = ladder(command, f"{plugin}:Cart", "--config", str(config))
    assert result.returncode == 2, result
    assert "importing" in result.stderr and "raised SystemExit: 3" in result.stderr


@pytest.mark.parametrize("at, raised", [("init", "SystemExit: 0"), ("init_interrupt", "KeyboardInterrupt")])
def test_sys_exit_or_keyboard_interrupt_in_init_is_an_init_failure(tmp_path: Path, at: str, raised: str):
    plugin, config, marker = misbehaving(tmp_path, at)
    result = ladder("run", f"{plugin}:Cart", "--config", str(config), "--duration", "5")
    assert result.returncode == 1, result
    assert f"init() failed: {raised}" in result.stderr
    assert marker.read_text() == "shutdown once"
