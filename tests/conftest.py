"""Fixtures shared by the test files, and the tiers every test file belongs to."""

import pytest

from hil.loop import shm

# Each test file's tier (the markers of pyproject.toml; README.md "Tests"). A test file missing
# here stops the collection: a new file must choose its tier.
TIERS = {
    # unit: one part in one process, against independent computations
    "test_claim.py": "unit",
    "test_collision.py": "unit",
    "test_contracts.py": "unit",
    "test_setup_schema.py": "unit",
    "test_compiled.py": "unit",
    "test_compiled_cache.py": "unit",
    "test_coordination.py": "unit",
    "test_cyclictest.py": "unit",
    "test_drivers.py": "unit",
    "test_export.py": "cli",
    "test_console.py": "cli",
    "test_console_runs.py": "cli",
    "test_console_setup.py": "cli",
    "test_console_rig.py": "cli",
    "test_console_xy.py": "cli",
    "test_ekf.py": "unit",
    "test_filters.py": "unit",
    "test_stalls.py": "unit",
    "test_identification.py": "unit",
    "test_impedance.py": "unit",
    "test_kinematics.py": "unit",
    "test_linear_import.py": "unit",
    "test_loop_ring.py": "unit",
    "test_loop_states.py": "unit",
    "test_loop_symbols.py": "unit",
    "test_loop_trigger.py": "unit",
    "test_model.py": "unit",
    "test_observer.py": "unit",
    "test_packed.py": "unit",
    "test_payload.py": "unit",
    "test_plant_truth.py": "unit",
    "test_predictor.py": "unit",
    "test_profiles.py": "unit",
    "test_safety.py": "unit",
    "test_safety_kernels.py": "unit",
    "test_stream_unit.py": "unit",
    "test_setup.py": "unit",
    "test_standin_drive_kernel.py": "unit",
    "test_standin_dynamics.py": "unit",
    "test_standin_friction.py": "unit",
    "test_standin_sensors.py": "unit",
    "test_service_security.py": "unit",
    "test_service_store.py": "unit",
    # wire: the drivers and the stand-in over real ptys, CAN buses and processes
    "test_bridge_budget.py": "wire",
    "test_drive_contract.py": "wire",
    "test_eds.py": "wire",
    "test_watchdog_kill.py": "wire",
    "test_wire_bridge.py": "wire",
    "test_wire_cia402.py": "wire",
    "test_wire_faults.py": "wire",
    "test_wire_nsk.py": "wire",
    "test_wire_sim.py": "wire",
    # hil: simulated HIL, the loop or a controller closing the loop on the stand-in
    "test_closed_loop_control.py": "hil",
    "test_dual_arm.py": "hil",
    "test_session.py": "hil",
    "test_trace_memory.py": "unit",
    "test_estimation_closed_loop.py": "hil",
    "test_estimators_standin.py": "hil",
    "test_flight_record.py": "hil",
    "test_joint_pd.py": "hil",
    "test_loop_armed.py": "hil",
    "test_loop_core.py": "hil",
    "test_loop_params.py": "hil",
    "test_loop_recorder.py": "hil",
    "test_loop_warmup.py": "hil",
    "test_profile_stall.py": "hil",
    "test_run_live.py": "hil",
    "test_safety_faults.py": "hil",
    "test_thesis_examples.py": "hil",
    # cli: the `hil` commands as a user runs them, in subprocesses
    "test_bench.py": "cli",
    "test_run_claim.py": "cli",
    "test_run_cli.py": "cli",
    "test_run_examples.py": "cli",
    "test_run_feedback.py": "cli",
    "test_run_free.py": "cli",
    "test_run_can.py": "cli",
    "test_safe_stop.py": "cli",
    "test_run_signals.py": "cli",
    "test_run_user_errors.py": "cli",
    "test_service_stream.py": "cli",
    "test_service_estop.py": "cli",
    "test_sweep.py": "cli",
    "test_service_api.py": "cli",
    "test_service_fuzz.py": "cli",
    "test_service_restart.py": "cli",
    "test_service_sim.py": "cli",
    "test_service_rig.py": "cli",
    "test_run_faults.py": "cli",
    "test_service_traces.py": "cli",
    "test_figure.py": "cli",
}


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by these markers
def pytest_collection_modifyitems(config, items):
    """Mark every test with its file's tier; a file without one is a usage error."""
    missing = sorted({item.path.name for item in items} - TIERS.keys())
    if missing:
        raise pytest.UsageError(
            f"test files without a tier: {', '.join(missing)}; add each to TIERS in "
            "tests/conftest.py (unit, wire, hil or cli)")
    for item in items:
        item.add_marker(TIERS[item.path.name])


@pytest.fixture
def prefix():
    """A fresh shared-memory prefix for one loop's segments; the test fails if any of them
    is left behind."""
    p = shm.new_prefix("hiltest")
    yield p
    leaked = shm.unlink_prefix(p)
    assert not leaked, f"leaked shared memory: {leaked}"
