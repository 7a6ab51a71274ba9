"""Fuzzing the MCU program with corrupted I2C bytes: how far can a flipped bit move the wheels?

The daemon's message sequence in "computer" mode is rebuilt with the real codec at the real
cadence (``mcu.writer.localization_rate_hz`` localization, duty cycles at ``controller.rate_hz``
from the daemon's own controller formulas driving a kinematic robot through waypoints and a turn
in place, enable bits and path points with resends, idle stops written twice, as the
i2c_writer does). It is fed to ``McuLogic`` cycle by cycle (200 Hz) twice: clean, and with every
write exposed to one corruption model. The figures compare the corrupted run with the clean run
of the same firmware settings:

* ``foreign``: the largest distance of an applied duty cycle from every value the daemon sent to
  that wheel within the watchdog time (``command_timeout_s`` + one period) -- a value nobody asked for, a
  lurch (a value sent a little earlier and still applied because the newer writes were lost is
  a delay, which the watchdog bounds in both firmwares);
* ``longest``: the longest stretch in which the applied DCs differ from the clean run by more
  than 5 percentage points (a lurch, or a true step applied late);
* ``keyboard_s``: time the corrupted run spent in keyboard motion (none is ever sent).

The seed's firmware (defences off) against ours (defaults): the defences bound a lurch by the
outlier threshold and keyboard motion to zero. The MCU alone is measured here; the daemon's echo
check (it cancels keyboard motion it did not ask for) comes on top.
"""

from __future__ import annotations

import math
import random

import pytest

from amrd.control.controller import control_command, duty_cycles, wheel_speeds
from amrd.protocol.i2c_messages import I2CCodec
from amrd.protocol.mcu_logic import McuLogic, McuParams

from test_mcu_logic import mcu_params

C = I2CCodec("seed")
CYCLE_S = 1.0 / 200.0
CONTROL_S = 1.0 / 20.0
SEED_FIRMWARE = {"keyboard_confirm": False, "keyboard_yields_to_autonomous": False, "dc_outlier_rejection": False, "dc_range_check": False}
SEEDS = range(4)


def daemon_sequence(p: McuParams | None = None) -> tuple[list[tuple[float, bytes]], list[tuple[float, float, float]]]:
    """(time, write) as the i2c_writer sends them, and (time, dcr, dcl) of every DC write."""
    p = p if p is not None else McuParams()
    writes: list[tuple[float, bytes]] = []
    sent_dc: list[tuple[float, float, float]] = []

    def dc(t: float, r: float, l: float, times: int = 1) -> None:
        for _ in range(times):
            writes.extend((t, w) for w in C.duty_cycles(r, l))
        sent_dc.append((t, r, l))

    def enable(t: float, lrb: int, prb: int, resends: int = 0) -> None:
        for k in range(resends + 1):
            writes.append((t + 0.15 * k, C.encode_enable(lrb, prb)))

    t = 0.0
    enable(0.0, 0, 0)
    while t < 1.0:  # idle: the controller's idle stop every 0.5 s, written twice (a stop)
        dc(t, 0.0, 0.0, times=2)
        t += 0.5
    enable(0.9, 1, 1, resends=3)  # echo late: resent
    pose = [0.0, 0.0, 0.0]
    waypoints = [(1.5, 0.0), (1.5, 1.2), (-0.3, 1.2), (-0.3, -0.4)]
    t = 1.0
    for i, target in enumerate(waypoints):
        writes.extend((t + 0.15 * k, w) for k in range(3) for w in C.path_point(*target))
        while math.hypot(target[0] - pose[0], target[1] - pose[1]) > 0.1:
            writes.extend((t, w) for w in C.localization(*pose))
            v, w = control_command(pose, target, p.controller.kv, p.controller.kw, p.controller.max_linear_speed_mps, p.controller.max_angular_speed_radps)
            if i == 2 and abs(math.atan2(target[1] - pose[1], target[0] - pose[0]) - pose[2]) > 0.3:
                v = 0.0  # this leg starts with a turn in place: opposite duty cycles
            wr, wl = wheel_speeds(v, w, p.robot.wheel_radius_m, p.robot.axle_length_m)
            dcr, dcl = duty_cycles(wr, wl, p.robot.wheel_radius_m, p.robot.duty_cycle.m, p.robot.duty_cycle.q, p.robot.duty_cycle.dc_min_pct, p.robot.duty_cycle.dc_max_pct,
                                   speed_limit_mps=p.controller.max_linear_speed_mps)
            dc(t, dcr, dcl)
            if int(t / 1.0) != int((t - CONTROL_S) / 1.0):
                enable(t, 1, 1)  # the enable echo was corrupted: resent
            pose[0] += v * math.cos(pose[2]) * CONTROL_S
            pose[1] += v * math.sin(pose[2]) * CONTROL_S
            pose[2] = math.remainder(pose[2] + w * CONTROL_S, 2 * math.pi)
            t += CONTROL_S
    dc(t, 0.0, 0.0, times=2)  # reached: stop
    enable(t, 1, 0)
    end = t + 2.0
    while t < end:
        t += 0.5
        dc(t, 0.0, 0.0, times=2)
    writes.sort(key=lambda tw: tw[0])  # resends were appended ahead of time; the sort is stable
    return writes, sent_dc


def corrupt(writes: list[tuple[float, bytes]], model: str, seed: int, p_write: float = 0.1, p_byte: float = 0.1) -> list[tuple[float, bytes]]:
    rng = random.Random(seed)
    out = []
    for t, w in writes:
        b = bytearray(w)
        if model == "bit" and rng.random() < p_write:  # one flipped bit in 10 % of the writes
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif model == "bits" and rng.random() < p_write:  # 2-3 flipped bits anywhere in the write
            for _ in range(rng.choice((2, 3))):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif model == "bytes":  # the simulated bus: each byte replaced by garbage with p_byte
            for i in range(len(b)):
                if rng.random() < p_byte:
                    b[i] ^= rng.randrange(1, 256)
        out.append((t, bytes(b)))
    return out


def run_mcu(p: McuParams, writes: list[tuple[float, bytes]], end_s: float) -> tuple[list[tuple[float, float]], list[bool]]:
    mcu = McuLogic(p)
    out, kb = [], []
    i, n = 0, len(writes)
    for k in range(int(end_s / CYCLE_S)):
        now = k * CYCLE_S
        while i < n and writes[i][0] <= now:
            mcu.on_i2c(writes[i][1], now)
            i += 1
        out.append(mcu.step(now))
        kb.append(mcu.keyboard_active(now))
    return out, kb


def lurch(p: McuParams, writes, sent_dc, clean, model: str, seed: int) -> dict[str, float]:
    bad, kb = run_mcu(p, corrupt(writes, model, seed), writes[-1][0] + 0.5)
    foreign = longest = run = 0.0
    j = 0
    window = int(p.mcu.firmware.command_timeout_s / CONTROL_S) + 4
    for k, ((r0, l0), (r1, l1)) in enumerate(zip(clean, bad)):
        now = k * CYCLE_S
        if max(abs(r1 - r0), abs(l1 - l0)) > 5.0:
            run += CYCLE_S
            longest = max(longest, run)
        else:
            run = 0.0
        if kb[k]:
            continue  # keyboard motion is counted on its own
        while j < len(sent_dc) and sent_dc[j][0] <= now:
            j += 1
        recent = [s for s in sent_dc[max(0, j - window):j] if now - s[0] <= p.mcu.firmware.command_timeout_s + CONTROL_S] or sent_dc[max(0, j - 1):j]
        for wheel, v in ((1, r1), (2, l1)):
            if v == 0.0:
                continue  # stopped (watchdog): never a lurch
            foreign = max(foreign, min(abs(v - s[wheel]) for s in recent) if recent else abs(v))
    return {"foreign": foreign, "longest": longest, "keyboard_s": sum(kb) * CYCLE_S}


def worst(p: McuParams, model: str) -> dict[str, float]:
    writes, sent = daemon_sequence(p)
    clean, _ = run_mcu(p, writes, writes[-1][0] + 0.5)
    figures = [lurch(p, writes, sent, clean, model, seed) for seed in SEEDS]
    return {k: max(f[k] for f in figures) for k in figures[0]}


def test_the_sequence_is_the_daemons_cadence_and_drives():
    writes, sent = daemon_sequence()
    assert all(C.decode(w) is not None for _, w in writes)  # every write is a legal Table 3.1 write
    driving = [s for s in sent if s[1] != 0.0 or s[2] != 0.0]
    assert len(driving) > 200 and any(s[1] * s[2] < 0 for s in driving)  # a turn in place too
    out, kb = run_mcu(McuParams(), writes, writes[-1][0] + 0.5)
    assert not any(kb) and max(abs(r) for r, _ in out) >= 15.0
    assert out[-1] == (0.0, 0.0)  # the final stop is applied


@pytest.mark.parametrize("model", ["bit", "bits", "bytes"])
def test_corrupted_bytes_move_the_wheels_at_most_by_the_outlier_threshold(model, capsys):
    seed_fw = worst(mcu_params(**SEED_FIRMWARE), model)
    ours = worst(McuParams(), model)
    with capsys.disabled():
        print(f"\n[mcu fuzz {model:5s}] seed firmware: foreign DC {seed_fw['foreign']:5.1f} %, longest deviation "
              f"{seed_fw['longest'] * 1000:4.0f} ms, keyboard motion {seed_fw['keyboard_s']:.2f} s | defended: foreign DC "
              f"{ours['foreign']:5.1f} %, longest deviation {ours['longest'] * 1000:4.0f} ms, keyboard motion {ours['keyboard_s']:.2f} s")
    p = McuParams()
    assert ours["keyboard_s"] == 0.0
    assert ours["foreign"] <= p.mcu.firmware.dc_jump_threshold_pct + 1e-6
    # lost writes delay a true step in both firmwares; the watchdog bounds it
    assert ours["longest"] <= p.mcu.firmware.command_timeout_s + 2 * CYCLE_S
    # the same bytes against the seed's firmware: a lurch larger than any defended one
    assert seed_fw["foreign"] > 2 * p.mcu.firmware.dc_jump_threshold_pct or seed_fw["keyboard_s"] > 0.5
