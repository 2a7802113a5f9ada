"""Two processes with one agent id, and the restarts that must not look like that.

Over UDP on 127.0.0.1 with an in-process CollabServer (a simulated network cannot hold two
senders with one id: there the address *is* the node id), plus AddressBinding's rules on a
fake clock and the server's refusal of a second, different submap under one (agent, submap id).
"""

from __future__ import annotations

import time

import pytest

from agents.collab_client import CollabClient, ServerRefusedError, make_agent_endpoint
from cgsim.comms import (REFUSAL_ID_IN_USE, REFUSAL_ID_STALE, REFUSAL_SUBMAP_CONFLICT, SERVER_ID, ReliableEndpoint,
                         UdpEndpoint)
from server.registry import ACTIVE, LEFT, AddressBinding
from server.runtime import CollabServer, ServerConfig, make_endpoint
from test_server_fixtures import FAST, KEY, K_SMALL, Mission, tiny_submap


class Loopback:
    """A CollabServer on a UDP socket and agents on their own sockets, stepped in one loop."""

    def __init__(self, tmp_path, config: ServerConfig = FAST):
        self.udp = UdpEndpoint()
        self.socks = [self.udp]
        self.state = tmp_path / "state"
        self.server = CollabServer(config, make_endpoint(self.udp, KEY, time.monotonic, state_dir=self.state,
                                                         config=config), state_dir=self.state)
        self.clients: list[CollabClient] = []
        self.errors: dict[int, ServerRefusedError] = {}  # index in clients -> what ended it

    def agent(self, aid: int, *, state_path=None, initial_sequence: int | None = None) -> CollabClient:
        udp = UdpEndpoint(peers={SERVER_ID: self.udp.address})
        self.socks.append(udp)
        if initial_sequence is None:
            ep = make_agent_endpoint(aid, udp, KEY, time.monotonic, state_path=state_path)
        else:
            ep = ReliableEndpoint(aid, udp, KEY, time.monotonic, initial_sequence=initial_sequence)
        c = CollabClient(aid, ep, state_path=state_path, heartbeat_interval_s=0.2)
        c.start(f"agent_{aid}_{len(self.clients)}", K_SMALL)
        self.clients.append(c)
        return c

    def run(self, seconds: float, until=None, skip=()) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.server.step()
            for i, c in enumerate(self.clients):
                if i in self.errors or i in skip:
                    continue
                try:
                    c.step()
                except ServerRefusedError as exc:
                    self.errors[i] = exc
            if until is not None and until():
                return
            time.sleep(0.002)

    def close(self):
        self.server.close()
        for s in self.socks:
            s.close()


@pytest.mark.parametrize("newcomer_sequence", [None, 100_000], ids=["replays", "fresh-sequences"])
def test_a_second_live_agent_with_the_same_id_is_refused_and_its_upload_never_counts(tmp_path, newcomer_sequence):
    """The user's report: two `cgsim agent` on the default --agent-id 1. Both said "uploaded": the
    server had kept one submap and dropped the other as a "duplicate". The newcomer starts at
    sequence 0, behind the first one (its datagrams are replays), or far ahead of it."""
    w = Loopback(tmp_path)
    try:
        first = w.agent(1)
        sub_first = tiny_submap(1, 0, seed=3, image_noise=True)
        first.upload_submap(sub_first)
        w.run(10.0, until=lambda: first.registered)
        assert first.registered
        second = w.agent(1, initial_sequence=newcomer_sequence)
        second.upload_submap(tiny_submap(1, 0, seed=4, image_noise=True, k=5))  # other bytes, same ids
        w.run(20.0, until=lambda: 1 in w.errors and first.upload_done(0))
        assert first.upload_done(0)
        exc = w.errors.get(1)
        assert exc is not None and exc.kind == REFUSAL_ID_IN_USE, exc
        host, port = w.clients[0].endpoint.channel.address
        assert exc.detail == f"agent id 1 is already in use by another live agent at {host}:{port}"
        assert not second.upload_done(0)
        assert 0 not in w.errors  # the incumbent was never disturbed
        guard = w.server.counters()["guard"]
        assert guard["agent_id_clash"] == 1
        clash = w.server.id_clashes[0]
        assert (clash.incumbent, clash.newcomer) == ((host, port), tuple(second.endpoint.channel.address))
        assert w.server.submaps == {(1, 0): len(sub_first.encode())}
        assert w.server.registry.get(1).inits == 1  # the newcomer's Init never got in
    finally:
        w.close()
    stored = w.state / "submaps" / "agent01_submap000000.cgsm"
    assert stored.read_bytes() == sub_first.encode()


def test_a_fresh_agent_on_an_id_that_one_used_and_left_is_told_instead_of_ignored(tmp_path):
    """The same mistake one after the other: the first agent uploaded and said Bye. The second
    starts its sequence numbers at 0, behind the first one's, so the replay window used to drop
    all it sent and it waited for its upload timeout, hearing nothing."""
    w = Loopback(tmp_path)
    try:
        first = w.agent(1)
        first.upload_submap(tiny_submap(1, 0, seed=3))
        w.run(10.0, until=lambda: first.upload_done(0))
        first.bye()
        w.run(10.0, until=lambda: w.server.registry.get(1).state == LEFT)
        w.run(0.5)  # its last heartbeats
        w.clients[0].endpoint.channel.close()  # the process is gone
        second = w.agent(1)
        second.upload_submap(tiny_submap(1, 0, seed=4))
        w.run(10.0, until=lambda: 1 in w.errors, skip={0})
        exc = w.errors.get(1)
        assert exc is not None and exc.kind == REFUSAL_ID_STALE, exc
        assert exc.detail.startswith("agent id 1 was used earlier in this mission")
        assert w.server.counters()["guard"]["agent_id_stale"] == 1 and not second.upload_done(0)
    finally:
        w.close()


def test_a_refused_agent_that_keeps_sending_is_dropped_and_told_again(tmp_path):
    w = Loopback(tmp_path)
    try:
        w.agent(1)
        w.run(10.0, until=lambda: w.clients[0].registered)
        second = w.agent(1)
        w.run(10.0, until=lambda: 1 in w.errors)
        assert 1 in w.errors
        # an old client that ignores the Bye: it goes on sending heartbeats
        from cgsim.comms import Bye, Heartbeat

        byes = []
        t_end = time.monotonic() + 2.5
        while time.monotonic() < t_end:
            second.endpoint.send(Heartbeat(0.0), SERVER_ID)
            byes += [r for r in second.endpoint.poll() if isinstance(r.message, Bye)]
            w.run(0.05, skip={1})
        guard = w.server.counters()["guard"]
        assert guard["agent_id_clash"] == 1 and guard["dropped_id_clash"] >= 10
        assert 2 <= len(byes) <= 4  # repeated about once a second, not once per datagram
    finally:
        w.close()


def test_an_agent_restarted_on_a_new_port_keeps_its_id_and_resumes_its_upload(tmp_path):
    w = Loopback(tmp_path)
    try:
        state = tmp_path / "agent1.json"
        a = w.agent(1, state_path=state)
        w.run(10.0, until=lambda: a.registered)
        m = tiny_submap(1, 0, k=6, seed=9, image_noise=True)
        a.upload_submap(m)
        a.step()  # the first window leaves; the process dies before the rest
        old_address = a.endpoint.channel.address
        a.endpoint.channel.close()
        w.clients.remove(a)
        w.run(0.05)  # the server takes in what was on its way
        n_frags = a.upload_status(0).fragment_count
        held = w.server.endpoint.reassembler.status(1, a.uploads[0])
        assert held is not None and not held.complete
        b = w.agent(1, state_path=state)  # a new process: new socket, new port, the same state file
        assert b.endpoint.channel.address != old_address
        assert b.upload_submap(m) == a.uploads[0]  # the same transfer, resumed
        w.run(30.0, until=lambda: b.upload_done(0))
        assert b.endpoint.stats.fragments_sent < n_frags  # it did not start from zero
        assert b.upload_done(0) and not w.errors
        guard = w.server.counters()["guard"]
        assert "agent_id_clash" not in guard
        assert guard.get("held_id_handover", 0) >= 1  # it waited for the handover, then took over
        assert w.server.addresses.address(1) == tuple(b.endpoint.channel.address)
        assert w.server.submaps == {(1, 0): len(m.encode())}
        assert w.server.registry.get(1).inits == 2
    finally:
        w.close()


# -- the rules, on a fake clock ------------------------------------------------------------------
A, B = ("10.0.0.1", 4000), ("10.0.0.2", 5000)


def test_binding_a_restart_takes_the_id_over_after_the_handover():
    ab = AddressBinding(2.0)
    assert ab.check(1, A, 0.0, True, None) == "ok"
    assert ab.check(1, A, 1.0, True, ACTIVE) == "ok"
    assert ab.check(1, B, 1.5, True, ACTIVE) == "held"  # A might still be alive
    assert ab.check(1, A, 1.6, True, ACTIVE) == "ok"  # within the grace: a late datagram of a dying A
    assert ab.check(1, B, 3.4, True, ACTIVE) == "held"
    assert ab.check(1, B, 3.6, True, ACTIVE) == "ok"  # A silent for the whole handover: B took over
    assert ab.address(1) == B and ab.take_refusals() == []
    assert ab.check(1, B, 10.0, True, ACTIVE) == "ok"


def test_binding_the_old_address_speaking_during_the_handover_is_a_clash():
    ab = AddressBinding(2.0)
    ab.check(1, A, 0.0, True, ACTIVE)
    assert ab.check(1, B, 1.0, False, ACTIVE) == "held"
    assert ab.check(1, A, 1.7, False, ACTIVE) == "ok" and ab.take_refusals() == []  # a replay proves nothing
    assert ab.check(1, A, 1.8, True, ACTIVE) == "ok"
    [(clash, new)] = ab.take_refusals()
    assert new and (clash.node_id, clash.incumbent, clash.newcomer) == (1, A, B)
    assert ab.check(1, B, 2.0, True, ACTIVE) == "refused"
    assert ab.take_refusals() == []  # told at 1.8: not again before 2.8
    assert ab.check(1, B, 2.9, True, ACTIVE) == "refused"
    assert [n for _, n in ab.take_refusals()] == [False]
    assert ab.address(1) == A and ab.refused == [clash]
    ab.expire(2.9 + 9.0)
    assert ab.refused == [clash]
    ab.expire(2.9 + 10.0)  # quiet for forget_s: forgotten
    assert ab.refused == [] and ab.check(1, B, 13.0, True, ACTIVE) == "held"


def test_binding_an_old_holder_back_after_a_takeover_is_a_clash_and_keeps_its_id():
    ab = AddressBinding(2.0)
    ab.check(1, A, 0.0, True, ACTIVE)
    ab.check(1, B, 1.0, True, ACTIVE)
    assert ab.check(1, B, 3.1, True, ACTIVE) == "ok"  # A's link was silent for 2 s: B took over
    assert ab.check(1, A, 3.2, True, ACTIVE) == "held"  # within the grace of the takeover
    assert ab.check(1, A, 4.0, True, ACTIVE) == "ok"  # A is alive, and can still be heard
    [(clash, _)] = ab.take_refusals()
    assert (clash.incumbent, clash.newcomer) == (A, B) and ab.address(1) == A
    assert ab.check(1, B, 4.1, True, ACTIVE) == "refused"


def test_binding_an_old_holder_that_only_replays_after_a_takeover_is_told_it_is_stale():
    """B ran the id's sequence numbers ahead: every packet of A is a replay now. Handing the id
    back to A would leave neither process heard, so B keeps it and A is refused as stale."""
    ab = AddressBinding(2.0)
    ab.check(1, A, 0.0, True, ACTIVE)
    ab.check(1, B, 1.0, True, ACTIVE)
    assert ab.check(1, B, 3.1, True, ACTIVE) == "ok"
    assert ab.check(1, A, 4.0, False, ACTIVE) == "refused"
    [(clash, _)] = ab.take_refusals()
    assert not clash.live and (clash.incumbent, clash.newcomer) == (B, A) and ab.address(1) == B
    assert ab.check(1, B, 4.1, True, ACTIVE) == "ok"


def test_binding_after_bye_a_new_address_takes_the_id_at_once_and_the_old_ones_tail_is_ignored():
    ab = AddressBinding(2.0)
    ab.check(1, A, 0.0, True, ACTIVE)
    assert ab.check(1, B, 1.0, True, LEFT) == "ok"
    assert ab.check(1, A, 2.0, True, ACTIVE) == "held"  # A's last heartbeats after its Bye
    assert ab.take_refusals() == [] and ab.address(1) == B


def test_binding_a_newcomer_behind_the_ids_sequence_numbers_is_refused_instead_of_taking_over():
    ab = AddressBinding(2.0)
    ab.check(1, A, 0.0, True, ACTIVE)
    assert ab.check(1, B, 1.0, False, LEFT) == "refused"  # after A's Bye: it could never be heard
    [(clash, new)] = ab.take_refusals()
    assert new and not clash.live and (clash.incumbent, clash.newcomer) == (A, B) and ab.address(1) == A
    C = ("10.0.0.3", 6000)  # a restart without its state file, while A is still taken for alive
    assert ab.check(1, C, 1.5, False, ACTIVE) == "held"
    assert ab.check(1, C, 3.6, False, ACTIVE) == "refused"
    assert [c.live for c, _ in ab.take_refusals()] == [False]


def test_binding_before_the_init_is_handled_the_first_address_is_protected_too():
    ab = AddressBinding(2.0)
    ab.check(1, A, 0.0, True, None)  # two processes start at once: neither is registered yet
    assert ab.check(1, B, 0.01, True, None) == "held"
    assert ab.check(1, B, 2.5, True, None) == "ok"  # A never spoke again: not live any more


# -- the same (agent, submap id) with other bytes ------------------------------------------------
def _process(w: Mission, aid: int, initial_sequence: int) -> CollabClient:
    """Another process with this id: its own message ids (`cgsim agent` starts them at random)
    and sequence numbers above the first one's (so that the replay window lets it in)."""
    ep = ReliableEndpoint(aid, w.net.endpoint(aid), KEY, w.clock, initial_sequence=initial_sequence,
                          initial_message_id=initial_sequence * 100)
    c = CollabClient(aid, ep)
    c.start(f"agent_{aid}", K_SMALL)
    w.clients[aid] = c
    return c


def test_a_different_submap_under_a_stored_id_is_refused_and_never_reported_complete(tmp_path):
    w = Mission(state_dir=tmp_path / "state")
    a = w.add_agent(1)
    first = tiny_submap(1, 0, seed=3)
    a.upload_submap(first)
    w.run(5.0, until=lambda: a.upload_done(0))
    assert a.upload_done(0)
    # the same id again, from another process, with another submap 0
    b = _process(w, 1, a.endpoint.next_sequence + 10_000)
    b.upload_submap(tiny_submap(1, 0, seed=4))
    with pytest.raises(ServerRefusedError) as info:
        w.run(10.0)
    assert info.value.kind == REFUSAL_SUBMAP_CONFLICT and "differs from the one this server already stored" \
        in info.value.detail
    assert not b.upload_done(0)
    assert b.upload_status(0).state != "done"  # the transfer itself was never reported complete
    guard = w.server.counters()["guard"]
    assert guard["submap_conflict"] == 1 and w.server.stats.submaps_received == 1
    assert (tmp_path / "state" / "submaps" / "agent01_submap000000.cgsm").read_bytes() == first.encode()
    assert (tmp_path / "state" / "rejected" / "agent01_submap000000.txt").read_text().startswith(
        REFUSAL_SUBMAP_CONFLICT)
    # the very same bytes again (a resumed upload the server had finished) are simply done
    del w.clients[1]
    c = _process(w, 1, b.endpoint.next_sequence + 10_000)
    c.upload_submap(first)
    w.run(5.0, until=lambda: c.upload_done(0))
    assert c.upload_done(0) and w.server.stats.submaps_duplicate == 1
    assert w.server.counters()["guard"]["submap_conflict"] == 1


def test_a_conflict_the_server_cannot_store_is_still_refused_and_loses_no_other_message(tmp_path, monkeypatch):
    """The refusal runs inside the endpoint's poll: an exception there (the disk full when the
    refused copy is kept) dropped the whole batch, other agents' completed messages included.
    And the refused sender forgets its upload, so a rerun with its state file does not resume
    a message the server will never answer."""
    import json

    w = Mission(state_dir=tmp_path / "state")
    a = w.add_agent(1)
    a.upload_submap(tiny_submap(1, 0, seed=3))
    w.run(5.0, until=lambda: a.upload_done(0))

    def disk_full(*args, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(w.server.store, "put_rejected", disk_full)
    ep = ReliableEndpoint(1, w.net.endpoint(1), KEY, w.clock, initial_sequence=a.endpoint.next_sequence + 10_000,
                          initial_message_id=7_000_000)
    b = CollabClient(1, ep, state_path=tmp_path / "b_state.json")
    b.start("agent_1", K_SMALL)
    w.clients[1] = b
    other = w.add_agent(2)
    b.upload_submap(tiny_submap(1, 0, seed=4))
    other.upload_submap(tiny_submap(2, 0, seed=5))
    with pytest.raises(ServerRefusedError) as info:
        w.run(10.0)
    assert info.value.kind == REFUSAL_SUBMAP_CONFLICT
    del w.clients[1]
    w.run(5.0, until=lambda: other.upload_done(0))
    assert other.upload_done(0) and w.server.stats.submaps_received == 2
    guard = w.server.counters()["guard"]
    assert guard["submap_conflict"] == 1 and guard.get("handler_error:put_rejected", 0) >= 1
    assert json.loads((tmp_path / "b_state.json").read_text())["uploads"] == {}


def test_cgsim_agent_message_ids_start_at_random_unless_the_state_file_says_where(tmp_path):
    from cgsim.comms import Heartbeat, ManualClock, SimulatedNetwork

    clock = ManualClock()
    net = SimulatedNetwork(clock)

    def first_mid(**kw):
        return make_agent_endpoint(1, net.endpoint(1), KEY, clock, **kw).send(Heartbeat(0.0), SERVER_ID)

    assert first_mid() == 0  # in-process missions stay reproducible
    assert len({first_mid(random_message_ids=True) for _ in range(4)}) == 4
    state = tmp_path / "client_state.json"
    ep = make_agent_endpoint(1, net.endpoint(1), KEY, clock, state_path=state, random_message_ids=True)
    CollabClient(1, ep, state_path=state)  # records the counters' ceilings
    used = ep.send(Heartbeat(0.0), SERVER_ID)
    # a restart continues above what the last run could have used (its resumed upload keeps its id)
    assert used < first_mid(state_path=state, random_message_ids=True) <= used + (1 << 21)


def test_the_id_check_leaves_a_normal_mission_alone():
    w = Mission()
    for aid in (1, 2):
        w.add_agent(aid)
    w.run(8.0)
    guard = w.server.counters()["guard"]
    assert not {"agent_id_clash", "agent_id_stale", "held_id_handover", "dropped_id_clash"} & set(guard)
    assert all(c.registered and c.refused is None for c in w.clients.values())
