"""The car-side receiver: check order, sessions, car identity, clamping, slew limits, the latching
watchdog, operator re-arms, and a 100000 packet stress run with zero wrong commands applied
(in-process, injected clocks)."""

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware.confio import ConfigError
from hardware.limits import Limits, clamp, slew
from hardware.protocol import FLAG_ARM, FLAG_OPEN, FLAG_STOP, Command, encode_command
from hardware.receiver import ARMED, DISARMED, MAX_SEQ_JUMP, TRIPPED, Receiver, ReceiverConfig

KEY = b"receiver-test-key-0123"
WALL0 = 1_700_000_000.0
SESSION = 0x5E55_1011
OPEN = FLAG_OPEN | FLAG_STOP


def pkt(seq, t, speed=0.3, steer=0.1, flags=0, key=KEY, session=SESSION, car_id=0):
    return encode_command(Command(seq, WALL0 + t, speed, steer, flags, session, car_id), key)


def feed(rx, seq, t, **kw):
    """Sends a packet built at time t and received at time t (mono == wall - WALL0)."""
    return rx.handle(pkt(seq, t, **kw), t, WALL0 + t)


def opened(rx, t=0.0, session=SESSION, seq=1):
    """Opens ``session`` on ``rx`` at time ``t`` (its opening stop, sequence number ``seq``)."""
    v = feed(rx, seq, t, speed=0.0, flags=OPEN, session=session)
    assert v.accepted, v
    return rx


def test_check_order_auth_then_sequence_then_freshness_then_finite():
    rx = opened(Receiver(key=KEY), seq=9)
    assert feed(rx, 10, 0.0, flags=FLAG_ARM).accepted
    # forged and old: authentication is judged first
    assert rx.handle(pkt(5, 0.01, key=b"forger-key-0123456789"), 0.01, WALL0 + 0.01).reason == "auth_bad"
    # old and stale: sequence first
    assert rx.handle(pkt(9, -5.0), 0.01, WALL0 + 0.01).reason == "old_seq"
    # stale and NaN: freshness first
    assert rx.handle(pkt(11, -5.0, speed=math.nan), 0.01, WALL0 + 0.01).reason == "stale"
    assert rx.handle(pkt(11, 0.01, speed=math.nan), 0.01, WALL0 + 0.01).reason == "non_finite"
    assert rx.handle(pkt(11, 0.5), 0.01, WALL0 + 0.01).reason == "future"
    assert rx.handle(pkt(11, 0.01, steer=-math.inf), 0.01, WALL0 + 0.01).reason == "non_finite"
    assert rx.last_seq == 10  # rejected packets leave the sequence where it was
    assert feed(rx, 11, 0.01).accepted


def test_duplicate_and_replay_rejected():
    rx = opened(Receiver(key=KEY), seq=2)
    data = pkt(3, 0.0, flags=FLAG_ARM)
    assert rx.handle(data, 0.0, WALL0).accepted
    assert rx.handle(data, 0.001, WALL0 + 0.001).reason == "old_seq"
    assert rx.handle(data, 5.0, WALL0 + 5.0).reason == "old_seq"


def test_non_finite_send_time_is_stale():
    rx = Receiver(started_wall=WALL0 - 1.0)
    for t in (math.nan, math.inf, -math.inf):
        assert rx.handle(encode_command(Command(1, t, 0.0, 0.1, OPEN)), 0.0, WALL0).reason == "stale"
    rx = Receiver()
    assert rx.handle(encode_command(Command(1, WALL0, 0.0, 0.1, OPEN)), 0.0, WALL0).accepted
    for t in (math.nan, math.inf, -math.inf):
        assert rx.handle(encode_command(Command(2, t, 0.1, 0.1)), 0.0, WALL0).reason == "stale"


def test_clamps_to_limits_and_slew_limits_output():
    lim = Limits(max_speed=0.93, min_steer=-0.38, max_steer=0.38, max_accel=2.5, max_steer_rate=3.2)
    rx = opened(Receiver(ReceiverConfig(limits=lim), key=KEY), seq=0)
    assert feed(rx, 1, 0.0, speed=50.0, steer=-3.0, flags=FLAG_ARM).accepted
    assert (rx.target_speed, rx.target_steer) == (0.93, -0.38)
    out = rx.tick(0.0)
    assert out.speed == 0.0 and out.steer == 0.0  # the first tick integrates no time
    t, prev = 0.0, out
    for k in range(1, 40):
        t = k * 0.01
        feed(rx, 1 + k, t, speed=50.0, steer=-3.0)
        out = rx.tick(t)
        assert abs(out.speed - prev.speed) <= 2.5 * 0.01 + 1e-12
        assert abs(out.steer - prev.steer) <= 3.2 * 0.01 + 1e-12
        prev = out
    assert out.speed == pytest.approx(0.93) and out.steer == pytest.approx(-0.38)


def test_slew_step_is_bounded_after_a_late_tick():
    rx = opened(Receiver(ReceiverConfig(timeout=5.0, max_age=4.0), key=KEY), seq=0)
    feed(rx, 1, 0.0, speed=0.9, flags=FLAG_ARM)
    rx.tick(0.0)
    out = rx.tick(1.0)  # a tick 1 s late may not jump to the target
    assert out.speed == pytest.approx(2.5 * rx.config.limits.max_dt)


def test_watchdog_trips_latches_and_needs_rearm():
    rx = opened(Receiver(ReceiverConfig(timeout=0.2), key=KEY), seq=0)
    feed(rx, 1, 0.0, speed=0.5, flags=FLAG_ARM)
    assert rx.state == ARMED
    assert not rx.tick(0.1).stopped
    # garbage, forged, replayed and stale packets keep arriving: none may feed the watchdog
    for i, t in enumerate([0.15, 0.18, 0.19, 0.195]):
        rx.handle(b"garbage", t, WALL0 + t)
        rx.handle(pkt(100 + i, t, key=b"forger-key-0123456789"), t, WALL0 + t)
        rx.handle(pkt(1, 0.0), t, WALL0 + t)
        rx.handle(pkt(50 + i, t - 1.0), t, WALL0 + t)
    assert not rx.tick(0.199).stopped
    out = rx.tick(0.201)
    assert out.stopped and out.speed == 0.0 and rx.state == TRIPPED and rx.trips == 1
    # fresh valid commands without FLAG_ARM do not restart the car
    for k in range(20):
        t = 0.25 + 0.01 * k
        assert feed(rx, 200 + k, t, speed=0.5).accepted
        assert rx.tick(t).stopped
    # nor do FLAG_ARM packets: a sender that stalled while still arming must not re-arm the car
    feed(rx, 300, 0.5, speed=0.5, flags=FLAG_ARM)
    assert rx.state == TRIPPED and rx.tick(0.51).stopped
    # nor a stop and more FLAG_ARM packets of the same session: a session arms the car once
    feed(rx, 301, 0.52, speed=0.0, flags=FLAG_STOP)
    assert rx.state == DISARMED and rx.tick(0.53).stopped
    assert feed(rx, 302, 0.54, speed=0.5, flags=FLAG_ARM).accepted
    assert rx.state == DISARMED and rx.tick(0.55).stopped
    # a new sender session does: its opening stop takes the car, its FLAG_ARM packets then arm it
    opened(rx, 0.56, session=SESSION + 1)
    assert feed(rx, 2, 0.57, speed=0.5, flags=FLAG_ARM, session=SESSION + 1).accepted
    assert rx.state == ARMED and not rx.tick(0.58).stopped
    # and the old session is shut out for good
    assert feed(rx, 303, 0.59, session=SESSION).reason == "other_session"


def test_watchdog_judges_command_age_not_arrival():
    rx = opened(Receiver(ReceiverConfig(timeout=0.2, max_age=0.12), key=KEY), seq=0)
    # sent at t=0, arrives 0.1 s late: it expires 0.2 s after it was sent, i.e. at t=0.2
    assert rx.handle(pkt(1, 0.0, flags=FLAG_ARM), 0.1, WALL0 + 0.1).accepted
    assert not rx.tick(0.19).stopped
    assert rx.tick(0.21).stopped


def test_local_rearm_arms_on_next_accepted_packet_only():
    rx = opened(Receiver(ReceiverConfig(timeout=0.2), key=KEY), seq=0)
    feed(rx, 1, 0.0, flags=FLAG_ARM)
    rx.tick(0.0)
    assert rx.tick(0.3).stopped and rx.state == TRIPPED
    rx.rearm()
    assert rx.tick(0.31).stopped  # nothing new has arrived yet
    assert rx.handle(b"junk", 0.32, WALL0 + 0.32).reason != "ok"
    assert rx.tick(0.33).stopped
    feed(rx, 2, 0.34)
    assert rx.state == ARMED and not rx.tick(0.35).stopped


def test_stop_flag_latches_a_stop():
    rx = opened(Receiver(key=KEY), seq=0)
    feed(rx, 1, 0.0, speed=0.5, flags=FLAG_ARM)
    rx.tick(0.0)
    rx.tick(0.05)
    feed(rx, 2, 0.06, speed=0.5, flags=FLAG_STOP)
    out = rx.tick(0.07)
    assert out.stopped and out.speed == 0.0 and rx.state == DISARMED
    feed(rx, 3, 0.08, speed=0.5)
    assert rx.tick(0.09).stopped


@pytest.mark.parametrize(
    "config",
    [
        ReceiverConfig(timeout=math.nan),
        ReceiverConfig(max_age=-1.0),
        ReceiverConfig(limits=Limits(max_speed=math.nan)),
        ReceiverConfig(limits=Limits(max_accel=math.inf)),
        ReceiverConfig(timeout=0.2, max_age=0.2),  # would expire on arrival
        ReceiverConfig(max_future=0.1),  # a skewed sender would outlast the timeout
        ReceiverConfig(limits=Limits(min_steer=0.2, max_steer=0.1)),
    ],
)
def test_receiver_built_in_python_checks_its_config(config):
    from hardware.confio import ConfigError

    with pytest.raises(ConfigError):
        Receiver(config, key=KEY)


def test_an_expired_deadline_trips_even_when_a_packet_comes_before_the_next_tick():
    """A loop that stalled 1 s (5 timeouts) between ticks must not let the next packet carry on."""
    rx = opened(Receiver(key=KEY), seq=0)
    feed(rx, 1, 0.0, flags=FLAG_ARM)
    assert not rx.tick(0.0).stopped
    assert feed(rx, 2, 1.0).accepted
    assert rx.state == TRIPPED and rx.trips == 1 and rx.tick(1.0).stopped


@pytest.mark.parametrize("key", [b"", b"short-key", "a-text-key-0123456789"])
def test_receivers_refuse_empty_short_or_text_keys(key):
    from hardware.keys import KeyConfigError
    from hardware.poses import MocapSource

    for build in (lambda: Receiver(key=key), lambda: MocapSource(port=0, key=key)):
        with pytest.raises(KeyConfigError, match="key"):
            build()


def test_starts_disarmed():
    rx = Receiver(key=KEY)
    assert feed(rx, 1, 0.0, speed=0.5).reason == "no_session"
    assert feed(rx, 2, 0.0, speed=0.5, flags=FLAG_ARM).reason == "no_session"
    assert rx.state == DISARMED and rx.tick(0.01).stopped


def test_clamp_and_slew_refuse_nan():
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            clamp(bad, -1.0, 1.0)
        with pytest.raises(ValueError):
            slew(0.0, bad, 1.0, 0.1)
    assert clamp(2.0, -1.0, 1.0) == 1.0 and slew(0.0, 1.0, 2.0, 0.1) == pytest.approx(0.2)


def legit_command(seq):
    """The legitimate sender's command for sequence ``seq`` (inside the limits)."""
    return 0.8 * math.sin(seq * 0.01), 0.35 * math.cos(seq * 0.013)


def test_stress_100000_packets_zero_wrong_commands():
    """Legitimate packets mixed with replays, forgeries, corruption, garbage, stale, future, NaN and
    inf packets, delivered out of order. Every accepted packet must be a legitimate, fresh, finite one
    with a sequence number above all before it; every output finite, within limits and slew."""
    rng = random.Random(1234)
    lim = Limits()
    cfg = ReceiverConfig(timeout=0.2, max_age=0.1, max_future=0.05, limits=lim)
    rx = Receiver(cfg, key=KEY)
    sent = {}  # seq -> (send time, speed, steer) of legitimate finite packets
    history = []  # legitimate encoded packets, for replays
    seq, t = 0, 0.0
    wrong = accepted = 0
    last_accepted_seq = -1
    prev = None
    n = 100_000
    for i in range(n):
        t += 0.001
        r = rng.random()
        if i == 0:
            seq += 1
            data = pkt(seq, t, 0.0, 0.0, OPEN)
            sent[seq] = (t, 0.0, 0.0)
        elif r < 0.55 or i < 5:
            seq += 1
            speed, steer = legit_command(seq)
            flags = FLAG_ARM if rng.random() < 0.01 or i < 5 else 0
            data = pkt(seq, t - rng.uniform(0.0, 0.02), speed, steer, flags)
            sent[seq] = (t, speed, steer)
            history.append(data)
        elif r < 0.63 and history:
            data = rng.choice(history[-200:])  # replay / duplicate / reordered
        elif r < 0.70:
            data = pkt(seq + rng.randint(1, 5), t, 0.77, 0.2, FLAG_ARM, key=b"forged-key-0123456789")
        elif r < 0.72:
            data = pkt(seq + 1, t, 0.77, 0.2, OPEN, session=rng.randrange(1, 2**64))  # another session
            data = data if rng.random() < 0.5 else pkt(seq + 1, t, 0.77, 0.2, FLAG_ARM, session=SESSION + 1)
        elif r < 0.76:
            data = pkt(seq + 1, t, 0.77, 0.2, FLAG_ARM, key=None)  # unsigned
        elif r < 0.82 and history:
            buf = bytearray(history[-1])
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
            data = bytes(buf)
        elif r < 0.86:
            data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 80)))
        elif r < 0.90:
            seq += 1
            data = pkt(seq, t - rng.uniform(0.2, 10.0), 0.77, 0.2)  # stale (and skips a sequence)
        elif r < 0.93:
            seq += 1
            data = pkt(seq, t + rng.uniform(0.1, 5.0), 0.77, 0.2)  # from the future
        else:
            seq += 1
            bad = rng.choice([math.nan, math.inf, -math.inf])
            data = pkt(seq, t, bad, 0.1) if rng.random() < 0.5 else pkt(seq, t, 0.1, bad)
        v = rx.handle(data, t, WALL0 + t)
        if v.accepted:
            accepted += 1
            s = v.command.seq
            ok = s in sent and s > last_accepted_seq and (rx.target_speed, rx.target_steer) == (sent[s][1], sent[s][2])
            wrong += not ok
            last_accepted_seq = s
        if i % 5 == 0:
            out = rx.tick(t)
            ok = (
                math.isfinite(out.speed)
                and math.isfinite(out.steer)
                and abs(out.speed) <= lim.max_speed
                and lim.min_steer <= out.steer <= lim.max_steer
            )
            if prev is not None:
                # a forced stop drops the speed at once by design; otherwise both are slew limited
                ok = ok and (out.stopped or abs(out.speed - prev.speed) <= lim.max_accel * 0.005 + 1e-9)
                ok = ok and abs(out.steer - prev.steer) <= lim.max_steer_rate * 0.005 + 1e-9
            if out.stopped:
                ok = ok and out.speed == 0.0
            wrong += not ok
            prev = out
    assert wrong == 0
    assert accepted > 0.3 * n
    for reason in ("old_seq", "auth_bad", "auth_missing", "stale", "future", "non_finite", "other_session"):
        assert rx.counts[reason] > 0, reason


_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-2.0, 2.0))
_event = st.tuples(
    st.sampled_from(["pkt", "pkt", "tick", "garbage", "rearm"]),
    _values,
    _values,
    st.integers(0, 7),
    st.floats(0.0, 0.3),
    st.booleans(),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(_event, max_size=60))
def test_any_event_sequence_keeps_outputs_finite_and_within_limits(events):
    lim = Limits()
    rx = Receiver(ReceiverConfig(), key=KEY)
    t, seq = 0.0, 0
    for kind, speed, steer, flags, dt, signed in events:
        t += dt
        if kind == "pkt":
            seq += 1
            flags = flags & (FLAG_ARM | FLAG_STOP)
            flags = OPEN if flags == FLAG_ARM | FLAG_STOP else flags
            rx.handle(pkt(seq, t, speed, steer, flags, KEY if signed else None), t, WALL0 + t)
        elif kind == "garbage":
            rx.handle(bytes([flags]) * int(speed) if math.isfinite(speed) and 0 <= speed < 2 else b"", t, WALL0 + t)
        elif kind == "rearm":
            rx.rearm()
        out = rx.tick(t)
        assert math.isfinite(out.speed) and math.isfinite(out.steer)
        assert abs(out.speed) <= lim.max_speed and lim.min_steer <= out.steer <= lim.max_steer
        assert not out.stopped or out.speed == 0.0


@pytest.mark.parametrize("arm_packets", [10, 100])
def test_a_restarted_car_ignores_the_old_sessions_arming_packets(arm_packets):
    """The car process restarts inside a session's arming window (the issue's trials: 65-107 ms after
    a SIGKILL): the new receiver never arms on that session's remaining ARM packets, nor on a late
    copy of its opening; only a session that opens after the new start does."""
    old = opened(Receiver(key=KEY, started_wall=WALL0 - 5.0), 0.0)
    assert feed(old, 2, 0.02, flags=FLAG_ARM).accepted and old.state == ARMED
    restart = 0.065
    rx = Receiver(key=KEY, started_wall=WALL0 + restart)
    late_opening = pkt(1, 0.0, 0.0, 0.1, OPEN)  # delayed in the network, arrives after the restart
    assert rx.handle(late_opening, restart + 0.01, WALL0 + restart + 0.01).reason == "before_start"
    t = restart
    for seq in range(3, arm_packets + 20):  # the rest of the arming window and beyond, at 50 Hz
        t += 0.02
        v = feed(rx, seq, t, speed=0.5, flags=FLAG_ARM if seq <= arm_packets + 1 else 0)
        assert v.reason == "no_session"
        assert rx.state == DISARMED and rx.tick(t).stopped
    # an operator starts a new session: it opens after the restart and arms
    opened(rx, t + 0.01, session=SESSION + 7)
    assert feed(rx, 2, t + 0.02, flags=FLAG_ARM, session=SESSION + 7).accepted
    assert rx.state == ARMED and not rx.tick(t + 0.03).stopped


def test_sessions_take_over_and_old_sessions_stay_out():
    rx = opened(Receiver(key=KEY), 0.0)
    assert feed(rx, 2, 0.01, flags=FLAG_ARM).accepted and rx.state == ARMED
    assert feed(rx, 5, 0.02, session=SESSION + 1).reason == "other_session"
    assert rx.state == ARMED
    opened(rx, 0.03, session=SESSION + 1)  # a second sender opens: the car stops and follows it
    assert rx.state == DISARMED and rx.tick(0.03).stopped
    assert feed(rx, 3, 0.04, flags=FLAG_ARM).reason == "other_session"
    # a late copy of the first session's opening does not take the car back
    assert feed(rx, 1, 0.05, speed=0.0, flags=OPEN).reason == "other_session"
    assert feed(rx, 17, 0.05, speed=0.0, flags=OPEN, session=SESSION + 2).reason == "bad_open"


def test_packets_for_another_car_are_refused():
    """Two cars that share a key (don't: give each its own) still follow only their own car_id."""
    cars = {i: Receiver(key=KEY, car_id=i) for i in (1, 2)}
    for i, rx in cars.items():
        for j in (1, 2):
            v = feed(rx, 1, 0.0, speed=0.0, flags=OPEN, car_id=j)
            assert v.accepted == (i == j) and (v.accepted or v.reason == "wrong_car")
        assert feed(rx, 2, 0.01, flags=FLAG_ARM, car_id=3 - i).reason == "wrong_car"
        assert rx.state == DISARMED
        assert feed(rx, 3, 0.02, flags=FLAG_ARM, car_id=i).accepted and rx.state == ARMED
    with pytest.raises(ConfigError, match="car_id"):
        Receiver(car_id=70000)
    with pytest.raises(ConfigError, match="car_id"):
        Receiver(car_id=1.0)


def test_the_highest_sequence_number_cannot_lock_the_car_out():
    """Version 1 took one accepted packet numbered 2**64 - 1 and then refused everything until the
    car restarted. Now such a jump is refused; a session that did lose its numbers (a jump beyond
    MAX_SEQ_JUMP, a long outage) is freed by an operator: SIGUSR1, or a new session."""
    top = 2**64 - 1
    rx = opened(Receiver(key=KEY), 0.0)
    assert feed(rx, 2, 0.01, flags=FLAG_ARM).accepted
    assert feed(rx, top, 0.02).reason == "seq_jump"
    assert feed(rx, top, 0.02, speed=0.0, flags=OPEN, session=SESSION + 1).reason == "bad_open"
    assert feed(rx, 3, 0.03).accepted and rx.last_seq == 3  # the session goes on
    assert feed(rx, 3 + MAX_SEQ_JUMP + 1, 0.04).reason == "seq_jump"
    assert feed(rx, 3 + MAX_SEQ_JUMP, 0.05).accepted  # the largest step allowed
    # the session lost more numbers than that: stuck, and the watchdog stops the car
    far = 3 + 3 * MAX_SEQ_JUMP
    assert feed(rx, far, 0.1).reason == "seq_jump"
    assert rx.tick(0.3).stopped and rx.state == TRIPPED
    rx.rearm()  # kill -USR1: the next valid packet is taken, its number whatever it is
    assert rx.tick(0.31).stopped
    assert feed(rx, far + 1, 0.32).accepted and rx.state == ARMED and not rx.tick(0.33).stopped
    assert feed(rx, far + 1, 0.34).reason == "old_seq"  # and the rules apply again from there
    # a new session frees it too
    rx = opened(Receiver(key=KEY), 0.0)
    assert feed(rx, 2, 0.01, flags=FLAG_ARM).accepted
    assert feed(rx, far, 0.02).reason == "seq_jump"
    opened(rx, 0.03, session=SESSION + 1)
    assert feed(rx, 2, 0.04, flags=FLAG_ARM, session=SESSION + 1).accepted and rx.state == ARMED


def test_rearm_adopts_a_session_that_never_opened():
    """A sender with ``arm_packets=0`` sends no opening: the car follows it only after kill -USR1."""
    rx = Receiver(key=KEY)
    assert feed(rx, 1, 0.0).reason == "no_session"
    rx.rearm()
    assert feed(rx, 2, 0.01, key=None).reason == "auth_missing"  # the other checks still apply
    assert feed(rx, 3, 0.02).accepted and rx.state == ARMED and rx.session == SESSION
    assert feed(rx, 4, 0.03, session=SESSION + 1).reason == "other_session"


def test_openings_sent_before_the_car_started_are_refused():
    rx = Receiver(key=KEY, started_wall=WALL0 + 1.0)
    assert rx.handle(pkt(1, 0.95, 0.0, 0.0, OPEN), 1.0, WALL0 + 1.0).reason == "before_start"
    assert rx.handle(pkt(2, 1.001, 0.0, 0.0, OPEN), 1.002, WALL0 + 1.002).accepted
