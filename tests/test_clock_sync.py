"""Device clock -> host clock: offset, drift, jitter, robustness to delay spikes, wraps and resets."""

from __future__ import annotations

import numpy as np
import pytest

from peopleflow.algorithms.clock_sync import ClockSync, Unwrapper

S = 1_000_000_000


def simulate(seconds: float, rate: float, drift_ppm: float, offset_s: float, seed: int = 1,
             spike_prob: float = 0.05, spike_ms: float = 60.0):
    """True scan times (host clock), device stamps, and receive times with spiky delays."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    true_host = 1_700_000_000 * S + (np.arange(n) * (S / rate)).astype(np.int64)
    device = ((true_host - true_host[0]) * (1 + drift_ppm * 1e-6)).astype(np.int64) + int(offset_s * S)
    delay = 0.8e6 + rng.exponential(0.3e6, n)  # ~1 ms network + scheduler
    spikes = rng.random(n) < spike_prob
    delay[spikes] += rng.uniform(5e6, spike_ms * 1e6, spikes.sum())
    host_rx = true_host + delay.astype(np.int64)
    return true_host, device, host_rx


def test_recovers_drift_and_offset_despite_delay_spikes():
    true_host, device, host_rx = simulate(180, 50, drift_ppm=80.0, offset_s=1234.5)
    cs = ClockSync()
    stamps = np.array([cs.stamp(int(d), int(h)) for d, h in zip(device, host_rx, strict=True)])
    # Device runs 80 ppm fast: host = device / (1 + 80e-6), i.e. drift about -80 ppm.
    assert cs.drift_ppm == pytest.approx(-80.0, abs=5.0)
    err_ms = (stamps - true_host) / 1e6
    late = err_ms[len(err_ms) // 3 :]
    # The line rides on the minimum delay (~0.8 ms): spikes of up to 60 ms do not pull it.
    assert np.all(np.abs(late) < 2.0), f"max error {np.abs(late).max():.2f} ms"
    naive = (host_rx - true_host) / 1e6  # stamping with the receive time
    assert np.abs(late).max() < 0.1 * naive.max()
    assert cs.jitter_ms > 0.1  # spikes show up as jitter, not as error
    assert np.all(np.diff(stamps) > 0)
    assert cs.offset_ms == pytest.approx((host_rx[-1] - device[-1]) / 1e6, abs=70.0)


def test_stamps_strictly_increasing_through_bursts():
    # A 2 s network stall, then everything buffered arrives at once.
    true_host, device, host_rx = simulate(30, 50, drift_ppm=0.0, offset_s=5.0, spike_prob=0.0)
    host_rx = host_rx.copy()
    stall = (true_host > true_host[0] + 10 * S) & (true_host < true_host[0] + 12 * S)
    host_rx[stall] = true_host[stall][-1] + 5_000_000
    cs = ClockSync()
    stamps = [cs.stamp(int(d), int(h)) for d, h in zip(device, host_rx, strict=True)]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    # Buffered scans keep their own times, not the burst's arrival time.
    burst = np.array(stamps)[stall]
    assert np.abs((burst - true_host[stall]) / 1e6).max() < 3.0
    assert all(s <= h for s, h in zip(stamps, host_rx, strict=True))  # never after arrival


def test_reset_keeps_stamps_increasing():
    cs = ClockSync()
    out = [cs.stamp(1_000 * S + i * 20_000_000, 5_000 * S + i * 20_000_000 + 1_000_000) for i in range(100)]
    cs.reset()  # device rebooted: its clock starts again near zero
    out += [cs.stamp(i * 20_000_000, 5_000 * S + 2_200_000_000 + i * 20_000_000) for i in range(100)]
    assert all(b > a for a, b in zip(out, out[1:], strict=False))
    assert out[150] == pytest.approx(5_000 * S + 2_200_000_000 + 50 * 20_000_000, abs=2_000_000)


@pytest.mark.parametrize("bits,unit_ns,period_ns", [(24, 1_000_000, 25_000_000), (32, 1_000, 20_000_000)])
def test_unwrap_counter_wrap(bits, unit_ns, period_ns):
    modulus = (1 << bits) * unit_ns
    u = Unwrapper(modulus)
    start = modulus - 50 * period_ns  # 50 scans before the wrap
    host0 = 7 * S
    seen = []
    for i in range(200):
        raw = (start + i * period_ns) % modulus
        dev, new = u.unwrap(raw, host0 + i * period_ns + 1_000_000)
        assert new == (i == 0)
        seen.append(dev)
    assert np.all(np.diff(seen) == period_ns)  # continuous across the wrap
    assert seen[-1] > modulus


def test_unwrap_detects_device_reset_and_long_gaps():
    modulus = (1 << 24) * 1_000_000  # Hokuyo: ms, 24 bits (4.66 h)
    u = Unwrapper(modulus)
    host = 100 * S
    u.unwrap(3_000 * S, host)
    u.unwrap(3_000 * S + 25_000_000, host + 25_000_000)
    # Power cycle 1 s later: the counter restarts near zero.
    _, new = u.unwrap(500_000_000, host + 1_100_000_000)
    assert new
    # Restart to a value slightly *ahead*: impossible for a continuous clock after 1 s.
    _, new = u.unwrap(500_000_000 + 60 * S, host + 2_100_000_000)
    assert new
    # A 5 h silence (longer than one wrap): continuous, and the full turn is counted.
    dev0, _ = u.unwrap(600 * S, host + 3 * S)
    dev1, new = u.unwrap((600 * S + 5 * 3600 * S) % modulus, host + 3 * S + 5 * 3600 * S)
    assert not new
    assert dev1 - dev0 == 5 * 3600 * S
    # A small step back (counter reset to a recent value) is a reset, not a near-full wrap.
    _, new = u.unwrap((600 * S + 5 * 3600 * S - 2 * S) % modulus, host + 3 * S + 5 * 3600 * S + S)
    assert new


def test_follow_maps_a_lagging_counter_of_the_same_clock():
    modulus = (1 << 32) * 1_000
    u = Unwrapper(modulus)
    tx_raw = 2_000  # transmission just after the wrap; the scan started 3 ms earlier, before it
    dev_tx, _ = u.unwrap(tx_raw * 1_000, 10 * S)
    scan_raw = ((tx_raw - 3_000) % (1 << 32)) * 1_000
    assert u.follow(scan_raw) == dev_tx - 3_000_000
