"""Channel model: latency, transmission, loss statistics, range, pose noise, determinism."""

import math

import numpy as np
import pytest

from coperc.comm.channel import Channel, ChannelConfig, Delivery


def run_link(channel, n, sender=1, receiver=0, period=0.1, n_bytes=1000, distance=10.0):
    return [channel.transmit(sender, receiver, i * period, n_bytes, distance) for i in range(n)]


def bursts(lost):
    """Lengths of the runs of consecutive losses."""
    out, run = [], 0
    for flag in lost:
        if flag:
            run += 1
        elif run:
            out.append(run)
            run = 0
    return out + ([run] if run else [])


def test_ideal_channel_and_transmission_time():
    d = Channel(ChannelConfig(), seed=0).transmit(1, 0, 2.5, 10_000, 5.0)
    assert d == Delivery(2.5, False, "delivered")
    ch = Channel(ChannelConfig(bandwidth_mbps=1.0, latency_ms=20.0), seed=0)
    d = ch.transmit(1, 0, 1.0, 125_000, 5.0)  # 1 Mbit at 1 Mbps: 1 s
    assert d.arrival_time == pytest.approx(1.0 + 1.0 + 0.020)


def test_link_is_a_fifo_queue():
    ch = Channel(ChannelConfig(bandwidth_mbps=8.0), seed=0)  # 1 MB/s
    first = ch.transmit(1, 0, 0.0, 100_000, 1.0)  # on the link 0.0 .. 0.1 s
    second = ch.transmit(1, 0, 0.05, 100_000, 1.0)  # waits for the first
    other = ch.transmit(2, 0, 0.05, 100_000, 1.0)  # another link does not
    assert first.arrival_time == pytest.approx(0.1)
    assert second.arrival_time == pytest.approx(0.2)
    assert other.arrival_time == pytest.approx(0.15)


def test_latency_statistics():
    ch = Channel(ChannelConfig(latency_ms=100.0, jitter_ms=30.0), seed=1)
    delays = np.array([d.arrival_time - i * 0.1 for i, d in enumerate(run_link(ch, 20_000))])
    assert delays.min() >= 0.100 and delays.max() <= 0.130
    assert delays.mean() == pytest.approx(0.115, abs=0.0005)
    assert delays.std() == pytest.approx(0.030 / math.sqrt(12), rel=0.03)  # uniform jitter


def test_independent_loss_statistics():
    ch = Channel(ChannelConfig(loss=0.2), seed=2)
    lost = [d.lost for d in run_link(ch, 40_000)]
    assert np.mean(lost) == pytest.approx(0.2, abs=0.01)
    assert np.mean(bursts(lost)) == pytest.approx(1 / 0.8, rel=0.05)
    assert {d.reason for d in run_link(ch, 100)} == {"lost", "delivered"}


@pytest.mark.parametrize("loss,burst", [(0.2, 4.0), (0.05, 10.0), (0.5, 2.0)])
def test_gilbert_elliott_statistics(loss, burst):
    ch = Channel(ChannelConfig(loss=loss, burst_length=burst), seed=3)
    lost = [d.lost for d in run_link(ch, 60_000)]
    assert np.mean(lost) == pytest.approx(loss, rel=0.1)
    assert np.mean(bursts(lost)) == pytest.approx(burst, rel=0.1)


def test_gilbert_elliott_unreachable_loss_rejected():
    with pytest.raises(ValueError, match="unreachable"):
        ChannelConfig(loss=0.7, burst_length=2.0)
    with pytest.raises(ValueError, match="loss"):
        ChannelConfig(loss=1.5)
    with pytest.raises(ValueError, match="bandwidth"):
        ChannelConfig(bandwidth_mbps=0.0)


def test_range_cut_off():
    ch = Channel(ChannelConfig(), seed=0)
    assert ch.transmit(1, 0, 0.0, 100, 70.0).reason == "delivered"
    far = ch.transmit(1, 0, 0.1, 100, 70.01)
    assert far == Delivery(None, True, "out_of_range")
    short = Channel(ChannelConfig(range_m=20.0), seed=0)
    assert short.transmit(1, 0, 0.0, 100, 25.0).reason == "out_of_range"


def test_deterministic_and_independent_of_link_order():
    cfg = ChannelConfig(latency_ms=50.0, jitter_ms=20.0, loss=0.3, burst_length=3.0, bandwidth_mbps=6.0)
    links = [(1, 0), (2, 0), (3, 0), (0, 1)]

    def outcomes(order, seed=7):
        ch = Channel(cfg, seed)
        got = {link: [] for link in links}
        for i in range(200):
            for s, r in order:
                got[(s, r)].append(ch.transmit(s, r, i * 0.1, 5000, 30.0))
        return got

    reference = outcomes(links)
    assert outcomes(list(reversed(links))) == reference
    assert outcomes(links, seed=8) != reference
    assert reference[(1, 0)] != reference[(2, 0)]


def test_same_seed_same_pattern_across_settings():
    # Common random numbers: a sweep over bandwidth or range keeps the loss pattern.
    a = Channel(ChannelConfig(loss=0.3, bandwidth_mbps=1.0), seed=5)
    b = Channel(ChannelConfig(loss=0.3, bandwidth_mbps=27.0), seed=5)
    assert [d.lost for d in run_link(a, 500)] == [d.lost for d in run_link(b, 500)]
    # Out-of-range messages draw like the others, so the rest keep their fate.
    c = Channel(ChannelConfig(loss=0.3), seed=5)
    mixed = [c.transmit(1, 0, i * 0.1, 1000, 100.0 if i % 3 == 0 else 10.0) for i in range(500)]
    plain = Channel(ChannelConfig(loss=0.3), seed=5)
    reference = run_link(plain, 500)
    in_range = [i for i in range(500) if i % 3]
    assert [mixed[i].lost for i in in_range] == [reference[i].lost for i in in_range]


def test_pose_noise():
    pose = (10.0, -5.0, 0.5)
    assert Channel(ChannelConfig(), seed=0).noisy_pose(1, pose) == pose
    ch = Channel(ChannelConfig(pose_noise=True), seed=4)
    noisy = np.array([ch.noisy_pose(1, pose) for _ in range(20_000)]) - pose
    np.testing.assert_allclose(noisy.mean(axis=0), 0.0, atol=0.01)
    np.testing.assert_allclose(noisy.std(axis=0), [0.2, 0.2, math.radians(0.2)], rtol=0.03)
    again = Channel(ChannelConfig(pose_noise=True), seed=4)
    assert again.noisy_pose(1, pose) == pytest.approx(tuple(np.array(pose) + noisy[0]))
    assert again.noisy_pose(2, pose) != again.noisy_pose(1, pose)
