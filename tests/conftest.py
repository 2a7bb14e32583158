"""The suite's shared fixtures, its tiers (markers by file) and ``--reverse``.

The tiers (markers registered in pyproject.toml; ``make test-fast`` runs what none of them marks):
``e2e`` a file that runs the daemon (or the demo) as a process, ``netns`` a test that needs a
private network namespace, ``slow`` one that takes more than a few seconds on its own, ``vcan``
the SocketCAN tier (tests/vcan marks its own files).  ``TIERS`` below is the one list of which
file or test is in which tier; a name in it that no longer exists is warned about, so that a
renamed file or test does not fall silently into the fast tier.

On several workers (``make test``: pytest-xdist, ``-n``), the controller compiles every numba
kernel once before the workers' first tests (:mod:`kernelwarm`), and the tests of one file run on
one worker (``--dist loadfile``: a file's module fixtures, such as one daemon for the file, stay
one).
"""

import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

# Every process of the suite compiles numba's kernels for a generic x86-64 CPU (set before numba is
# first imported, below): the vcan tier's guest, whose emulated CPU LLVM names differently, then
# loads the same compiled kernels from the checkout's cache instead of compiling its own
# (tests/vcan/vcanhelp.kernels_for_guest).
os.environ.setdefault("NUMBA_CPU_NAME", "generic")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import kernelwarm  # noqa: E402
import pytest  # noqa: E402

from arrowd.config import load_model  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "arrow.yaml"
TESTS = Path(__file__).resolve().parent

#: marker -> test files under tests/ (the whole file) or "file::test" (that test, every
#: parametrization of it)
TIERS = {
    "e2e": [
        "test_e2e_daemon.py",
        "test_e2e_demo.py",
        "test_e2e_faults.py",
        "test_e2e_reboot.py",
        "test_fuzz_daemon.py",
        "test_daemon_access.py",
        "test_daemon_can.py",
        "test_daemon_lifecycle.py",
        "test_daemon_process.py",
        "test_daemon_signals.py",
        "test_boot_wait.py",
        "test_pdo_extras_daemon.py",
        "test_late_drives.py::test_status_lists_the_awaited_drive_while_the_socket_serves",
        "test_late_drives.py::test_requests_that_need_the_drives_are_refused_while_waiting",
        "test_late_drives.py::test_once_the_drive_is_powered_on_the_daemon_homes_and_moves",
        "test_late_drives.py::test_sigterm_while_waiting_ends_the_daemon_with_nothing_left",
        "test_shm.py::test_killed_daemons_leave_shm_as_it_was_after_the_next_start",
        "test_systemd.py::test_daemon_notifies_ready_watchdog_and_stopping",
        "test_live.py",
        "test_tune_study.py",
    ],
    "netns": [
        "test_batchio.py::test_batched_path_over_udp_can_in_a_private_network_namespace",
        "test_udpcan.py::test_udp_can_in_a_private_network_namespace",
        "test_can_crossprocess.py",
        "test_chaos.py",
        "test_tune_dask_tcp.py",
    ],
    # more than about 2.5 s each on the shared 2-core machine (pytest --durations), or a module
    # fixture that long: long lockstep runs, a wheel and a venv, arrowctl against a fake daemon
    "slow": [
        "test_install.py",
        "test_pdo_extras.py::test_the_row_and_the_status_block_carry_the_extras_every_cycle",
        "test_drive_reboot.py",
        "test_drive_variants.py::test_a_cst_only_drive_with_homing_method_null_starts_and_homes",
        "test_drive_variants.py::test_another_vendors_drive_starts_and_homes_through_the_cycle",
        "test_drive_variants.py::test_a_home_switch_on_another_bit_active_low_homes",
        "test_tune.py::test_two_objectives_give_a_pareto_front_and_the_same_seed_the_same_trials",
        "test_control_closed_loop.py",
        "test_drive_bank.py",
        "test_adaptation.py::test_a_following_error_during_the_reference_run_freezes_the_bounded_estimates",
        "test_adaptation.py::test_estimates_driven_outward_stop_at_their_bounds",
        "test_batchio.py::test_the_lockstep_plant_over_udp_sockets_batched_and_per_frame",
        "test_can_closed_loop.py::test_extended_l1_over_can_matches_the_run_without_can",
        "test_cli.py::test_report_plots_and_bad_file",
        "test_cli.py::test_report_prints_rms_from_a_run_file",
        "test_cli.py::test_report_shows_the_friction_estimates_in_si",
        "test_cli.py::test_run_bad_file_refused_locally_naming_the_line",
        "test_cli.py::test_run_csv_sends_samples_records_and_waits",
        "test_cli.py::test_run_no_wait_returns_at_once",
        "test_cli.py::test_run_refused_by_daemon_names_the_file_line",
        "test_cli.py::test_run_that_faults_exits_1_with_the_fault",
        "test_cli.py::test_run_yaml_converts_degrees",
        "test_cli.py::test_simple_commands_and_controller",
        "test_commissioning.py::test_a_fault_while_disabled_is_latched_with_its_error_code",
        "test_commissioning.py::test_bad_parameter_file_stops_check_naming_config_file_line_and_object",
        "test_commissioning.py::test_dump_drives_names_a_drive_that_does_not_boot",
        "test_commissioning.py::test_dump_drives_of_the_six_simulated_drives_reads_back_with_canopen",
        "test_compiled.py::test_closed_loop_kernels_equal_the_oracles",
        "test_compiled.py::test_configure_cache_before_import_and_no_numba_at_import",
        "test_compiled.py::test_velocity_estimator_kernel",
        "test_compiled.py::test_the_cycle_kernels_warm_up_compiles_each_for_its_own_signature",
        "test_control.py::test_projection_keeps_estimates_in_bounds_under_adversarial_inputs",
        "test_cycle.py::test_a_6_ms_feedback_gap_mid_move_is_bridged_within_5_um_and_ends_without_a_velocity_step",
        "test_cycle.py::test_a_slipped_encoder_at_rest_is_inconsistent_and_quick_stops",
        "test_cycle.py::test_configured_then_disabled_with_brakes_holding",
        "test_cycle.py::test_drive_fault_in_statusword",
        "test_cycle.py::test_estop_from_running_quick_stops",
        "test_cycle.py::test_first_sample_must_be_at_the_current_pose",
        "test_cycle.py::test_following_error_at_rest_holds_in_control",
        "test_cycle.py::test_following_error_during_motion_decelerates_along_the_path_and_holds",
        "test_cycle.py::test_holding_keeps_the_pose_under_gravity",
        "test_cycle.py::test_homing_fails_naming_the_axis_without_switch",
        "test_cycle.py::test_homing_finds_the_true_offsets_and_moves_to_home",
        "test_cycle.py::test_missing_feedback",
        "test_cycle.py::test_motion_refused_before_homing",
        "test_cycle.py::test_stop_decelerates_to_rest_and_holds",
        "test_cycle.py::test_trajectory_runs_and_a_second_is_refused_while_running",
        "test_daemon_start.py::test_socketcan_cell_on_a_kernel_without_socketcan",
        "test_fault_matrix.py::test_fault_during_the_reference_trajectory",
        "test_fault_matrix.py::test_tpdo_drops_at_a_low_rate_are_bridged_without_a_fault",
        "test_homing_can.py::test_homing_from_a_start_with_switches_on_ends_at_x0_with_the_true_offsets",
        "test_logsetup.py::test_arrowd_under_a_journal_stream_prefixes_its_lines_and_its_cycle_processes",
        "test_perf_equivalence.py::test_compiled_kernels_equal_the_python_stages",
        "test_perf_equivalence.py::test_fused_rk4_stages_equal_the_numpy_stages",
        "test_safety.py::test_the_reference_trajectory_tracked_by_extended_l1_never_fires",
        "test_safety.py::test_a_frozen_encoder_on_the_reference_trajectory_is_named",
        "test_safety.py::test_a_reading_one_period_late_is_no_fault_a_reading_that_stays_wrong_is",
        "test_safety.py::test_bridged_readings_are_not_tested_for_consistency_and_hold_the_count",
        "test_steady.py::test_a_bridged_cycle_holds_the_count_of_inconsistent_readings_as_the_phases_do",
        "test_steady.py::test_a_cycle_after_an_overrun_takes_the_steady_path_with_the_numbers_of_the_phases",
        "test_steady.py::test_a_cycle_with_a_tpdo_missing_takes_the_steady_path_with_the_numbers_of_the_phases",
        "test_steady.py::test_a_fault_found_on_the_steady_path_is_the_phases_fault",
        "test_steady.py::test_an_inconsistent_encoder_found_on_the_steady_path_is_the_phases_fault",
        "test_steady.py::test_homing_ending_in_a_cycle_with_a_tpdo_missing_is_the_phases",
        "test_steady.py::test_the_tpdo_missing_that_is_the_fault_is_found_as_in_the_phases",
        "test_streaming.py::test_compiled_trajectory_terms_equal_the_numpy_reference",
        "test_streaming.py::test_start_check_goes_ahead_only_when_a_slower_check_still_gains",
        "test_homing_can.py::test_a_home_switch_that_never_comes_is_a_homing_fault_naming_its_axis",
        "test_homing_sequence.py::test_every_approach_stops_on_its_target_within_a_trapezoids_time",
        "test_homing_sequence.py::test_homing_from_every_corner_of_the_workspace_at_theta_20_deg",
        "test_homing_can.py::test_homed_from_the_issues_pose_and_after_an_estop_mid_trajectory_homing_again_ends_at_x0",
        "test_homing_can.py::test_unhomed_from_a_corner_of_the_workspace_homing_ends_at_x0_with_the_true_offsets",
        "test_homing_can.py::test_a_stop_during_the_move_to_x0_before_the_search_ends_homing_there_still_homed",
        "test_perf_equivalence.py::test_compiled_kernels_equal_the_numpy_reference",
        "test_plant_dynamics.py::test_rk4_with_exact_lag_converges",
        "test_plant_dynamics.py::test_halving_the_step_changes_the_rms_error_by_less_than_one_percent",
        "test_steady.py::test_homing_takes_the_steady_path_with_the_numbers_of_the_phases",
        "test_steady.py::test_the_overrun_that_is_the_fault_is_found_as_in_the_phases",
        "test_steady.py::test_a_failing_homing_and_a_stop_during_homing_on_the_steady_path_are_the_phases",
        "test_steady.py::test_a_streamed_trajectory_takes_the_steady_path_with_the_same_numbers",
        "test_steady.py::test_the_steady_path_gives_the_numbers_of_the_phases",
        "test_streaming.py::test_cycle_follows_a_streamed_trajectory_as_the_whole_one_and_stops_on_an_underrun",
        "test_streaming.py::test_the_compiled_condition_check_is_numpy_s_on_both_sides_of_the_limit",
        "test_rtcheck_latency.py::test_the_latency_test_writes_every_figure_consistently",
        "test_mcap.py::test_the_live_channels_go_into_a_recording_s_context",
        "test_mcap.py::test_a_recording_as_mcap_equals_the_npz_of_the_same_rows",
        "test_ros2_export.py::test_export_writes_a_bag_rosbags_and_mcap_ros2_read_back",
        "test_systemd.py::test_precompile_compiles_every_kernel_the_configuration_needs",
        "test_systemd.py::test_precompile_names_the_kernel_that_fails",
    ],
}


def pytest_addoption(parser):
    parser.addoption("--reverse", action="store_true",
                     help="run the collected tests in reverse order (a check that they do not "
                          "depend on the tests before them)")


def pytest_terminal_summary(terminalreporter, config):
    """Under xdist the vcan tier's line (tests/vcan/conftest.py is not loaded in the controller)."""
    tier = shared_dir() / "tier.json" if is_xdist_controller(config) and shared_dir() else None
    if tier is not None and tier.exists():
        sys.path.insert(0, str(TESTS / "vcan"))
        import vcanhelp

        vcanhelp.write_summary(terminalreporter, json.loads(tier.read_text()))


def pytest_unconfigure(config):
    if is_xdist_controller(config) and shared_dir() is not None:
        shutil.rmtree(shared_dir(), ignore_errors=True)


def _tier_entries():
    for marker, names in TIERS.items():
        for name in names:
            file, _, test = name.partition("::")
            yield marker, file, test


def _stale(what: str) -> None:
    warnings.warn(pytest.PytestConfigWarning(f"tests/conftest.py TIERS: {what}"), stacklevel=2)


SHARED_ENV = kernelwarm.SHARED_ENV
KERNELS_READY = kernelwarm.KERNELS_READY
#: upper bound for the one compilation of every kernel (a cold cache on a loaded machine)
KERNELS_S = 900.0


def is_xdist_controller(config) -> bool:
    return (not hasattr(config, "workerinput") and config.pluginmanager.hasplugin("xdist")
            and bool(config.getoption("numprocesses", None)) and config.getoption("dist", "no") != "no")


def shared_dir() -> Path | None:
    """The directory of this run's workers, None when the tests run in one process."""
    path = os.environ.get(SHARED_ENV)
    return Path(path) if path else None


def pytest_configure(config):
    if is_xdist_controller(config) and SHARED_ENV not in os.environ:
        shared = Path(tempfile.mkdtemp(prefix="arrow-suite-"))
        os.environ[SHARED_ENV] = str(shared)            # the workers inherit it
        kernelwarm.start(shared / KERNELS_READY)
    missing = sorted({f for _, f, _ in _tier_entries() if not (TESTS / f).is_file()})
    if missing:
        config.issue_config_time_warning(
            pytest.PytestConfigWarning(f"tests/conftest.py TIERS: no test file {', '.join(missing)}"), 2)


@pytest.hookimpl(tryfirst=True)           # before -m deselects by marker
def pytest_collection_modifyitems(config, items):
    by_file: dict[str, list] = {}
    for item in items:
        if item.path.is_relative_to(TESTS):
            by_file.setdefault(item.path.relative_to(TESTS).as_posix(), []).append(item)
    for marker, file, test in _tier_entries():
        collected = by_file.get(file, [])
        if not test:
            for item in collected:
                item.add_marker(marker)
            continue
        chosen = [it for it in collected if it.originalname == test]
        if collected and not chosen:
            _stale(f"no test {test} in {file}")
        for item in chosen:
            item.add_marker(marker)
    if config.getoption("--reverse"):
        items.reverse()


@pytest.fixture(scope="session", autouse=True)
def _kernels_compiled():
    """On a worker, the first test waits for the controller's compilation of the kernels."""
    shared = shared_dir()
    if shared is not None:
        why = kernelwarm.wait(shared / KERNELS_READY, KERNELS_S)
        if why:
            warnings.warn(pytest.PytestWarning(f"tests/conftest.py: {why}; each test compiles what it "
                                               f"needs"), stacklevel=1)
    yield


@pytest.fixture
def short_tmp():
    """A directory with a short path, removed after the test: an AF_UNIX socket's path holds at
    most 107 bytes, and pytest's ``tmp_path`` can be longer."""
    with tempfile.TemporaryDirectory(prefix="arrow-t", dir="/tmp") as d:
        yield Path(d)


@pytest.fixture(scope="session")
def config_path() -> Path:
    return CONFIG


@pytest.fixture(scope="session")
def model():
    return load_model(CONFIG)


@pytest.fixture(autouse=True)
def _close_cycles():
    """Shut down every cycle a test opened with cyclehelp.plant_cycle (buses, plant)."""
    yield
    helper = sys.modules.get("cyclehelp")
    if helper is not None:
        helper.close_all()
