"""ImpairedChannel: the mission's link conditions on a real UDP path (distributed mode)."""

import json
import time

import pytest

from cgsim.comms import SERVER_ID, ConfigError, LinkConfig, UdpEndpoint
from cgsim.comms.impair import ImpairedChannel, impairments_to_dict, load_impairments


def _send_and_collect(seed: int, cfg: LinkConfig, n: int = 300):
    rx = UdpEndpoint()
    tx_udp = UdpEndpoint(peers={SERVER_ID: rx.address})
    tx = ImpairedChannel(tx_udp, 3, {SERVER_ID: cfg}, seed=seed)
    got, sent_at = {}, {}
    try:
        for i in range(n):
            sent_at[i] = time.monotonic()
            tx.send(i.to_bytes(4, "little"), SERVER_ID)
        t_end = time.monotonic() + 4.0 + cfg.latency_s  # generous: a loaded 2-core machine
        while time.monotonic() < t_end and (tx.held or len(got) < n):
            tx.poll(0.0)
            for _, d in rx.poll(0.0):
                got[int.from_bytes(d[:4], "little")] = time.monotonic()
            time.sleep(0.001)
        return got, sent_at, tx.link(SERVER_ID).stats
    finally:
        rx.close()
        tx_udp.close()


def test_loss_and_latency_are_applied_and_seeded():
    cfg = LinkConfig(loss=0.5, latency_s=0.03)
    got, sent_at, st = _send_and_collect(7, cfg)
    assert st.packets_sent == 300 and st.dropped["loss"] == 300 - len(got)
    assert 0.4 < len(got) / 300 < 0.6
    assert all(got[i] - sent_at[i] >= 0.03 - 1e-3 for i in got)  # held for the latency
    again, _, _ = _send_and_collect(7, cfg)
    assert set(again) == set(got)  # the n-th datagram meets the same fate for the same seed
    other, _, _ = _send_and_collect(8, cfg)
    assert set(other) != set(got)


def test_unimpaired_destination_passes_straight_through():
    rx = UdpEndpoint()
    tx_udp = UdpEndpoint(peers={SERVER_ID: rx.address})
    tx = ImpairedChannel(tx_udp, 3, {}, seed=0)  # no config for the server, no default
    try:
        tx.send(b"hello", SERVER_ID)
        deadline = time.monotonic() + 4.0
        out = []
        while not out and time.monotonic() < deadline:
            out = rx.poll(0.0)
        assert [d for _, d in out] == [b"hello"] and tx.held == 0 and tx.link(SERVER_ID) is None
    finally:
        rx.close()
        tx_udp.close()


def test_impairment_file_round_trip_and_errors(tmp_path):
    links = {0: LinkConfig(loss=0.1), 5: LinkConfig.gilbert_elliott(0.3, 4.0, latency_s=0.02, bandwidth_bps=1e6)}
    p = tmp_path / "net.json"
    p.write_text(json.dumps(impairments_to_dict(11, links)))
    seed, back = load_impairments(p)
    assert seed == 11 and back == links
    p.write_text(json.dumps({"seed": 1, "links": {"2": {"loss": 2.0}}}))
    with pytest.raises(ConfigError):
        load_impairments(p)
    p.write_text(json.dumps({"seed": 1, "links": {"2": {"lossy": 0.1}}}))
    with pytest.raises(ConfigError, match="links"):
        load_impairments(p)
    with pytest.raises(ConfigError, match="readable"):
        load_impairments(tmp_path / "missing.json")
