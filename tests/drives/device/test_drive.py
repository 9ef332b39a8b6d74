"""The CiA 402 profile of the emulated drive: state machine, modes, clamping, stops, faults."""

from __future__ import annotations

import math

import pytest

from drives.cia402 import Cia402State, OperationMode
from drives.device import Cia402Drive
from drives.process_image import Actuals
from drives.trace import emcy_frame, sdo_upload

ID = 5
S = Cia402State


def state_of(node: Cia402Drive) -> Cia402State:
    """The drive's state (a call, so that mypy does not keep a narrowed ``node.state``)."""
    return node.state


def _cw(bench, word: int) -> None:
    assert bench.write(ID, 0x6040, 0, word, 2) == 0


def _enable(bench, mode: int = 10) -> None:
    assert bench.write(ID, 0x6060, 0, mode, 1) == 0
    _cw(bench, 0x06)
    _cw(bench, 0x0F)


def test_boots_into_switch_on_disabled(bench, drive) -> None:
    assert state_of(drive) is S.SWITCH_ON_DISABLED
    assert bench.read(ID, 0x6041) == 0x0250
    assert drive.command.enabled is False


def test_walk_by_sdo_and_statuswords(bench, drive) -> None:
    steps = [
        (0x06, 0x0231, S.READY_TO_SWITCH_ON),
        (0x07, 0x0233, S.SWITCHED_ON),
        (0x0F, 0x0237, S.OPERATION_ENABLED),
        (0x07, 0x0233, S.SWITCHED_ON),
        (0x06, 0x0231, S.READY_TO_SWITCH_ON),
        (0x00, 0x0250, S.SWITCH_ON_DISABLED),
    ]
    for word, statusword, state in steps:
        _cw(bench, word)
        assert (bench.read(ID, 0x6041), state_of(drive)) == (statusword, state), hex(word)


def test_switch_on_and_enable_in_one_controlword(bench, drive) -> None:
    _cw(bench, 0x06)
    _cw(bench, 0x0F)
    assert state_of(drive) is S.OPERATION_ENABLED
    assert drive.command.enabled


def test_modes_of_operation(bench, drive) -> None:
    for mode in (10, 9, 8, 0):
        assert bench.write(ID, 0x6060, 0, mode, 1) == 0
        assert bench.read(ID, 0x6061) == mode
        assert drive.command.mode == mode
    assert bench.write(ID, 0x6060, 0, 1, 1) == 0x06090030  # profile position: not offered
    assert bench.read(ID, 0x6061) == 0
    _enable(bench, 10)
    assert bench.read(ID, 0x6041) == 0x1237  # bit 12: follows the command value (CSx)
    assert bench.write(ID, 0x6060, 0, 9, 1) == 0  # switching on the fly
    assert drive.command.mode is OperationMode.CYCLIC_SYNCHRONOUS_VELOCITY


def test_rpdo_with_an_unsupported_mode_keeps_the_last_one(bench, drive) -> None:
    for index, sub, value, size in [
        (0x1403, 1, 0x00000505, 4),  # RPDO4 = controlword + modes of operation
    ]:
        assert bench.write(ID, index, sub, value, size) == 0
    _enable(bench, 10)
    bench.exchange("000#0105")
    bench.exchange("505#0F0003", "080#")
    assert drive.value(0x6060) == 3
    assert drive.value(0x6061) == 10
    bench.exchange("505#0F0008", "080#")
    assert drive.value(0x6061) == 8


@pytest.mark.parametrize(("target", "clamped"), [(5000, 3000), (-4000, -3000), (2999, 2999)])
def test_target_torque_is_clamped_with_bit_11(bench, drive, target: int, clamped: int) -> None:
    _enable(bench, 10)
    assert bench.write(ID, 0x6071, 0, target, 2) == 0
    assert drive.command.torque_permille == clamped
    assert bool(bench.read(ID, 0x6041) & 0x0800) == (target != clamped)
    assert bench.read(ID, 0x6071, signed=True) == target  # what the master wrote stays readable


def test_out_of_range_target_torque_on_the_wire(bench, drive) -> None:
    _enable(bench, 10)
    bench.exchange("000#0105")
    bench.exchange("205#0F00FF7F")  # 32767 per mille
    (tpdo,) = bench.exchange("080#")
    statusword = int.from_bytes(bytes.fromhex(tpdo[4:8]), "little")
    assert statusword & 0x0800
    assert drive.command.torque_permille == 3000
    assert state_of(drive) is S.OPERATION_ENABLED


def test_velocity_and_position_clamps(bench, drive) -> None:
    assert bench.write(ID, 0x607F, 0, 1000, 4) == 0
    assert bench.write(ID, 0x607D, 1, -500, 4) == 0
    assert bench.write(ID, 0x607D, 2, 500, 4) == 0
    _enable(bench, 9)
    assert bench.write(ID, 0x60FF, 0, -2000, 4) == 0
    assert drive.command.velocity_inc_s == -1000
    assert bench.read(ID, 0x6041) & 0x0800
    assert bench.write(ID, 0x6060, 0, 8, 1) == 0
    assert not bench.read(ID, 0x6041) & 0x0800  # CSP: position 0 is inside the limits
    assert bench.write(ID, 0x607A, 0, 900, 4) == 0
    assert drive.command.position_inc == 500
    assert bench.read(ID, 0x6041) & 0x0800


@pytest.mark.parametrize(
    ("position", "velocity", "target", "applied"),
    [
        (400, 0, 100, 100),  # inside the limits: as commanded
        (500, 0, 100, 0),  # at the upper limit: no torque outward ...
        (600, 0, 100, 0),  # ... nor beyond it
        (600, 0, -100, -100),  # back inward: as commanded
        (-500, 0, -100, 0),  # at the lower limit
        (0, 1001, 100, 0),  # faster than 0x607F: no torque along the motion
        (0, 1001, -100, -100),  # braking: as commanded
        (0, -1001, -100, 0),
    ],
)
def test_cst_honours_the_software_and_speed_limits(
    bench, drive, plant, position: int, velocity: int, target: int, applied: int
) -> None:
    assert bench.write(ID, 0x607F, 0, 1000, 4) == 0
    assert bench.write(ID, 0x607D, 1, -500, 4) == 0
    assert bench.write(ID, 0x607D, 2, 500, 4) == 0
    plant.actuals = Actuals(position_inc=position, velocity_inc_s=velocity)
    _enable(bench, 10)
    assert bench.write(ID, 0x6071, 0, target, 2) == 0
    assert drive.command.torque_permille == applied
    assert bool(bench.read(ID, 0x6041) & 0x0800) == (applied != target)


def test_csp_target_reached_and_following_error(bench, drive, plant) -> None:
    assert bench.write(ID, 0x6065, 0, 1000, 4) == 0
    _enable(bench, 8)
    plant.actuals = Actuals(position_inc=40)
    bench.exchange("080#")
    assert bench.read(ID, 0x6041) & 0x3400 == 0x1400  # reached (window 100), follows, no error
    assert bench.write(ID, 0x607A, 0, 2000, 4) == 0
    assert bench.read(ID, 0x6041) & 0x3400 == 0x3000  # following error, not reached


def test_csv_target_reached(bench, drive, plant) -> None:
    _enable(bench, 9)
    assert bench.write(ID, 0x60FF, 0, 50_000, 4) == 0
    plant.actuals = Actuals(velocity_inc_s=49_500)
    bench.exchange("080#")
    assert bench.read(ID, 0x6041) & 0x0400  # within 0x606D = 1000
    plant.actuals = Actuals(velocity_inc_s=40_000)
    bench.exchange("080#")
    assert not bench.read(ID, 0x6041) & 0x0400


@pytest.mark.parametrize(
    ("option", "ramp", "final"),
    [
        (1, 6553600.0, S.SWITCH_ON_DISABLED),
        (2, 13107200.0, S.SWITCH_ON_DISABLED),
        (3, math.inf, S.SWITCH_ON_DISABLED),
        (6, 13107200.0, S.QUICK_STOP_ACTIVE),
    ],
)
def test_quick_stop(bench, drive, plant, option: int, ramp: float, final: Cia402State) -> None:
    assert bench.write(ID, 0x605A, 0, option, 2) == 0
    _enable(bench, 10)
    plant.actuals = Actuals(velocity_inc_s=100_000)
    bench.exchange("080#")
    _cw(bench, 0x02)
    assert state_of(drive) is S.QUICK_STOP_ACTIVE
    command = drive.command
    assert (command.enabled, command.stopping, command.deceleration_inc_s2) == (True, True, ramp)
    assert bench.read(ID, 0x6041) == 0x0217
    bench.advance(0.01)  # still turning
    assert state_of(drive) is S.QUICK_STOP_ACTIVE
    plant.actuals = Actuals(velocity_inc_s=300)  # below the threshold 0x606F = 1000
    bench.advance(0.01)  # the drive samples while it stops, SYNC or not
    assert state_of(drive) is final
    if final is S.QUICK_STOP_ACTIVE:
        assert bench.read(ID, 0x6041) == 0x0617  # target reached: standstill
        _cw(bench, 0x0F)  # transition 16
        assert state_of(drive) is S.OPERATION_ENABLED
    else:
        assert drive.command.enabled is False


def test_quick_stop_option_0_disables_at_once(bench, drive, plant) -> None:
    assert bench.write(ID, 0x605A, 0, 0, 2) == 0
    _enable(bench, 10)
    plant.actuals = Actuals(velocity_inc_s=100_000)
    _cw(bench, 0x02)
    assert state_of(drive) is S.SWITCH_ON_DISABLED
    assert drive.command.enabled is False


def test_a_stop_without_standstill_ends_after_the_stop_timeout(bench, plant) -> None:
    node = Cia402Drive(
        ID, clock=bench.clock, send=bench.pair.device_send, sample=plant, stop_timeout_s=0.5
    )
    bench.add(node)
    _enable(bench, 10)
    plant.actuals = Actuals(velocity_inc_s=100_000)  # never comes to rest
    _cw(bench, 0x02)
    bench.advance(0.4)
    assert state_of(node) is S.QUICK_STOP_ACTIVE
    bench.advance(0.1)
    assert state_of(node) is S.SWITCH_ON_DISABLED
    assert node.command.enabled is False


def test_halt(bench, drive, plant) -> None:
    assert bench.write(ID, 0x605D, 0, 2, 2) == 0
    _enable(bench, 9)
    plant.actuals = Actuals(velocity_inc_s=100_000)
    _cw(bench, 0x010F)
    assert state_of(drive) is S.OPERATION_ENABLED
    assert drive.command.stopping
    assert drive.command.deceleration_inc_s2 == 13107200.0
    assert not bench.read(ID, 0x6041) & 0x1400
    plant.actuals = Actuals(velocity_inc_s=0)
    bench.advance(0.001)
    assert bench.read(ID, 0x6041) & 0x0400  # at rest
    _cw(bench, 0x0F)
    assert not drive.command.stopping


def test_plant_fault_and_reset_on_rising_edge_once_the_cause_is_gone(bench, drive, plant) -> None:
    _enable(bench, 10)
    plant.actuals = Actuals(velocity_inc_s=100_000, fault_code=0x2310)
    assert bench.exchange("080#") == [emcy_frame(ID, 0x2310, 0x03)]
    assert state_of(drive) is S.FAULT_REACTION_ACTIVE
    assert drive.command.stopping
    assert drive.command.deceleration_inc_s2 == 13107200.0  # 0x605E = 2: quick stop ramp
    assert bench.read(ID, 0x6041) == 0x021F
    plant.actuals = Actuals(velocity_inc_s=0, fault_code=0x2310)
    bench.exchange("080#")
    assert state_of(drive) is S.FAULT
    assert bench.read(ID, 0x6041) == 0x0218
    assert bench.read(ID, 0x603F) == 0x2310
    assert drive.command.enabled is False
    _cw(bench, 0x80)  # rising edge, but the cause is present: refused
    assert state_of(drive) is S.FAULT
    plant.actuals = Actuals()  # cause gone
    bench.exchange("080#")
    _cw(bench, 0x80)  # bit 7 still high: no edge
    _cw(bench, 0x86)
    assert state_of(drive) is S.FAULT
    _cw(bench, 0x00)
    assert bench.exchange(sdo_upload(ID, 0x1001))  # nothing reset yet
    assert state_of(drive) is S.FAULT
    bench.send("605#2B40600080000000")
    bench.advance()
    # the reset is processed in the SDO write: its EMCY precedes the SDO response
    assert bench.received() == [emcy_frame(ID, 0x0000, 0x00), "585#6040600000000000"]
    assert state_of(drive) is S.SWITCH_ON_DISABLED
    assert bench.read(ID, 0x603F) == 0
    assert bench.read(ID, 0x1003, 1) == 0x2310  # history keeps it


def test_fault_reaction_option_0_frees_the_motor_at_once(bench, drive, plant) -> None:
    assert bench.write(ID, 0x605E, 0, 0, 2) == 0
    _enable(bench, 10)
    plant.actuals = Actuals(velocity_inc_s=100_000, fault_code=0x4310)
    bench.exchange("080#")
    assert state_of(drive) is S.FAULT
    assert drive.command.enabled is False


def test_fault_injection_over_the_bus(bench, drive) -> None:
    _enable(bench, 10)
    assert bench.write(ID, 0x2001, 0, 0x3210, 2) == 0
    assert bench.other == [emcy_frame(ID, 0x3210, 0x05)]
    assert state_of(drive) is S.FAULT  # at rest: the reaction ends at once
    _cw(bench, 0x00)
    _cw(bench, 0x80)
    assert state_of(drive) is S.FAULT  # injected cause still there
    assert bench.write(ID, 0x2001, 0, 0, 2) == 0
    _cw(bench, 0x00)
    _cw(bench, 0x80)
    assert state_of(drive) is S.SWITCH_ON_DISABLED


def _lose_master_heartbeat(bench) -> None:
    assert bench.write(ID, 0x1016, 1, (1 << 16) | 50, 4) == 0
    _enable(bench, 10)
    bench.exchange("000#0105", "701#05")
    bench.advance(0.051)


@pytest.mark.parametrize(
    ("option", "state"),
    [
        (0, S.OPERATION_ENABLED),
        (1, S.FAULT),
        (2, S.SWITCH_ON_DISABLED),
        (3, S.SWITCH_ON_DISABLED),  # quick stop at rest: option 2 ends in SWITCH ON DISABLED
    ],
)
def test_abort_connection_option(bench, drive, option: int, state: Cia402State) -> None:
    assert bench.write(ID, 0x6007, 0, option, 2) == 0
    _lose_master_heartbeat(bench)
    assert state_of(drive) is state
    if state is S.FAULT:
        assert drive.value(0x603F) == 0x8130


def test_sync_loss_takes_the_abort_connection_reaction(bench, drive) -> None:
    assert bench.write(ID, 0x1006, 0, 2000, 4) == 0  # 2 ms cycle
    _enable(bench, 10)
    bench.exchange("000#0105", "080#")
    bench.advance(0.0031)
    assert state_of(drive) is S.FAULT  # 0x6007 = 1, at rest: the fault reaction ends at once
    assert drive.value(0x603F) == 0x8100
    assert drive.command.enabled is False


def test_quick_stop_on_connection_loss_brakes(bench, drive, plant) -> None:
    assert bench.write(ID, 0x6007, 0, 3, 2) == 0
    plant.actuals = Actuals(velocity_inc_s=50_000)
    _lose_master_heartbeat(bench)
    assert state_of(drive) is S.QUICK_STOP_ACTIVE
    assert drive.command.stopping


def test_fault_after_connection_loss_is_reset_only_when_the_master_is_back(bench, drive) -> None:
    _lose_master_heartbeat(bench)  # 0x6007 = 1 by default
    bench.received()
    assert state_of(drive) is S.FAULT
    _cw(bench, 0x00)
    _cw(bench, 0x80)
    assert state_of(drive) is S.FAULT  # heartbeat still missing
    bench.exchange("701#05")
    _cw(bench, 0x00)
    _cw(bench, 0x80)
    assert state_of(drive) is S.SWITCH_ON_DISABLED


def test_a_fault_from_bus_off_is_reset_once_the_master_starts_the_node_again(bench, drive) -> None:
    """Out of bus off (EMCY 0x8140, a communication error): PRE-OPERATIONAL (0x1029) and FAULT
    (0x6007 = 1); the fault reset is refused while the error lasts, the master's NMT start ends
    it (EMCY 0x0000), then the reset edge is accepted."""
    _enable(bench, 10)
    bench.exchange("000#0105")
    bench.received()
    drive.bus_off_recovered(bench.clock())
    sent = bench.received()
    assert "085#4081110000000000" in sent  # EMCY 0x8140, error register 0x11
    assert state_of(drive) is S.FAULT
    _cw(bench, 0x00)
    _cw(bench, 0x80)
    assert state_of(drive) is S.FAULT  # the communication error lasts
    started = bench.exchange("000#0105")
    assert any(f.startswith("085#0000") for f in started), started  # EMCY 0x0000: error reset
    _cw(bench, 0x00)
    _cw(bench, 0x80)
    assert state_of(drive) is S.SWITCH_ON_DISABLED


def test_nmt_stop_while_enabled_faults_while_disabled_does_not(bench, drive) -> None:
    bench.exchange("000#0105", "000#0205")
    assert state_of(drive) is S.SWITCH_ON_DISABLED
    bench.exchange("000#8005")
    _enable(bench, 10)
    bench.exchange("000#0105", "000#0205")
    assert state_of(drive) is S.FAULT
    assert drive.value(0x603F) == 0x8100
    bench.exchange("000#8005")
    _cw(bench, 0x00)
    _cw(bench, 0x80)
    assert state_of(drive) is S.SWITCH_ON_DISABLED  # no lasting cause


def test_reset_node_restarts_the_state_machine(bench, drive) -> None:
    _enable(bench, 10)
    bench.exchange("000#8105")
    assert state_of(drive) is S.SWITCH_ON_DISABLED
    assert drive.command.enabled is False
    assert bench.read(ID, 0x6060) == 0


def test_scaling_objects_refused_while_the_power_stage_is_on(bench, drive) -> None:
    _enable(bench, 10)
    assert bench.write(ID, 0x608F, 1, 4096, 4) == 0x08000022
    assert bench.write(ID, 0x6076, 0, 2000, 4) == 0x08000022
    _cw(bench, 0x00)
    assert bench.write(ID, 0x608F, 1, 4096, 4) == 0
    assert bench.write(ID, 0x6076, 0, 2000, 4) == 0


def test_actual_values_wrap_like_a_drive_counter(bench, drive, plant) -> None:
    plant.actuals = Actuals(position_inc=2**31 + 5, torque_permille=40_000)
    assert bench.read(ID, 0x6064, signed=True) == -(2**31) + 5
    assert bench.read(ID, 0x6077, signed=True) == 32767


def test_drive_command_only_enabled_where_torque_may_flow(bench, drive) -> None:
    seen = {}
    for word in (0x06, 0x07, 0x0F, 0x02):
        _cw(bench, word)
        seen[state_of(drive)] = drive.command.enabled
    assert seen == {
        S.READY_TO_SWITCH_ON: False,
        S.SWITCHED_ON: False,
        S.OPERATION_ENABLED: True,
        S.SWITCH_ON_DISABLED: False,  # quick stop at rest ends at once
    }
