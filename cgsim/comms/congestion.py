"""Per-peer congestion control of the reliable transport: a BBR-like rate and delay model.

Why a rate/delay model and not loss-based (Reno/CUBIC) or LEDBAT: the links this transport
is built for are lossy radios, where 30-50 % of datagrams vanish *at random* and say nothing
about congestion. A loss-based controller halves its window on every loss and collapses
there. LEDBAT ignores loss but needs a one-way delay measurement (we only have round trips,
whose ack half also queues) and a target delay that must be tuned per link. BBR (Cardwell et
al., ACM Queue 2016; draft-cardwell-iccrg-bbr-congestion-control) measures what a queue-free
operating point needs, the bottleneck rate and the propagation round trip, and paces at that
rate with about 2 x BDP in flight: no standing queue, and loss only matters through the rate
estimate.

Changes to BBR for random loss (each found by measurement, benchmarks/comms.py --cc):
- *Rate samples that random loss does not bias.* Plain BBR's samples count delivered bytes per
  ack interval, which on a link with random loss p reads (1 - p) x the bottleneck; probing at
  1.25 x that then settles below the link rate and shrinks further once 1.25 (1 - p) < 1, i.e.
  above 20 % loss (BBRv1's known failure). Here a sample counts every byte *sent* between X,
  the newest fragment acked when P left, and P, lost ones included: the path is FIFO, so all of
  them crossed the bottleneck between X's and P's departures, which the arrivals of their acks
  bracket. A datagram lost on a radio used its airtime all the same (simlink serialises it
  before the loss draw). (Counting RACK's lost bytes into the samples instead made bursts of
  loss detections read 30 % above the link; dividing the delivery rate by an estimated loss
  rate made the max filter pick binomial noise.) The price: tail drops of an overfull queue
  read as rate too; the window and the delay guard keep a sender from getting there.
- *Delay guard.* A max filter of noisy samples (jitter, poll steps) runs a few % high, and a
  pacer 3 % above the link fills any window with queue. Once per round: if even the smallest
  RTT of the last round stood more than max(``queue_target_s``, min RTT / 2) above min RTT,
  PROBE_BW paces at the drain gain until it is gone (samples meanwhile count as app-limited).
- *Ack-clock window.* On a lossy path most fragments "in flight" were delivered with their ack
  lost, or lost and not yet known; a window of 2 x BDP (6 fragments at 50 KB/s) then sees no
  ack at all every few round trips and waits for a timeout. The window is at least one BDP
  plus :attr:`BbrLite.ack_clock_fragments`, sized from the measured fragments per useful ack.
  The endpoint also sends a probe when the window is full and acks stopped (tail-loss probe).
- PROBE_RTT lasts a fixed time once in flight is down, and is given up (keeping the old
  minimum) if lost acks keep the count up.

The model (all per peer, on the transport's clock, no randomness, so a seeded simulation is
reproducible):
- rate samples as above, interval max(send interval, ack interval) (as
  draft-cheng-iccrg-delivery-rate-estimation); samples shorter than min RTT, from
  retransmissions, or taken while the sender had nothing to send (app-limited: they may raise
  the estimate, not lower it) are ignored;
- ``btl_bw``: the max of those over the last ``bw_window_rounds`` round trips (rounds, not
  seconds: an outage does not age the estimate);
- ``min_rtt``: the min of first-transmission round trips; after ``min_rtt_window_s`` without
  a new minimum, PROBE_RTT (in flight down to max(1 fragment, BDP / 2) for max(0.2 s, 2 min
  RTT)) measures it again, so a standing queue does not become the new minimum;
- states STARTUP (pacing and cwnd gain 2/ln 2, until the rate grew less than 25 % for three
  rounds), DRAIN (pacing gain ln 2 / 2 until in flight <= BDP), PROBE_BW (pacing gains
  1.25, 0.75, 1 x 6, one min RTT each and at least two fragments' time: the periodic probe up
  and its drain), PROBE_RTT;
- ``cwnd`` = max(cwnd gain x BDP, BDP + ack-clock fragments, ``min_cwnd``); ``pacing_rate`` =
  pacing gain x btl_bw, at least one fragment per min RTT. Before the first sample:
  ``initial_cwnd``, no pacing.
- ``loss_rate`` (an EWMA of RACK's verdicts per fragment) is for diagnostics only.

The controller only does arithmetic; :class:`cgsim.comms.reliable.ReliableEndpoint` decides
what may go out (it keeps a priority lane that ignores pacing and the window: see there).
"""

from __future__ import annotations

import math
from collections import deque

STARTUP, DRAIN, PROBE_BW, PROBE_RTT = "startup", "drain", "probe_bw", "probe_rtt"
HIGH_GAIN = 2.0 / math.log(2.0)  # 2.885: doubles the sending rate every round in STARTUP
PROBE_BW_GAINS = (1.25, 0.75, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
PROBE_RTT_S = 0.2
LOSS_EWMA = 1.0 / 64  # weight of one fragment's verdict in loss_rate

# Fields of the send snapshot stored with every fragment in flight (a tuple, for speed).
# REF_*: the reference fragment X, the newest first transmission acked when this one left.
SNAP_DELIVERED, SNAP_REF_ACK_TIME, SNAP_REF_SENT_TIME, SNAP_APP_LIMITED, SNAP_SENT, SNAP_REF_SENT_BYTES = range(6)


class BbrLite:
    """BBR-like congestion state of the path to one peer (mutable runtime state).

    Bytes are datagram bytes (headers included); rates bytes/s; times seconds of the clock.
    The endpoint reports every reliable datagram sent (:meth:`on_send`), every datagram of any
    kind it puts on the path (:meth:`charge`, for pacing), losses (:meth:`on_lost`,
    :meth:`on_give_up`), acks (:meth:`on_ack`) and asks :meth:`can_send` before bulk data.
    """

    __slots__ = ("mss", "initial_cwnd", "min_cwnd", "cwnd_gain_probe", "probe_gain", "bw_window_rounds",
                 "min_rtt_window_s", "pacing_slack_s", "queue_target_s", "delivered", "lost", "sent_bytes", "ref",
                 "app_limited", "inflight", "round_count", "next_round_delivered", "_bw_rounds",
                 "max_delivery_rate", "loss_rate", "min_rtt", "min_rtt_stamp", "state", "full_bw", "full_bw_count",
                 "filled", "cycle_index", "cycle_stamp", "next_send_time", "rate_samples", "ack_gap",
                 "_sent_since_ack", "_probe_rtt_min", "_probe_rtt_done", "_probe_rtt_deadline", "probe_rtt_count",
                 "_round_rtt_min", "recent_rtt", "queue_high", "queue_drains")

    def __init__(self, mss: int, *, initial_cwnd_fragments: int = 10, min_cwnd_fragments: int = 4,
                 cwnd_gain: float = 2.0, probe_gain: float = 1.25, bw_window_rounds: int = 10,
                 min_rtt_window_s: float = 10.0, pacing_slack_s: float = 0.02, queue_target_s: float = 0.01) -> None:
        self.mss = int(mss)
        self.initial_cwnd = initial_cwnd_fragments * self.mss
        self.min_cwnd = min_cwnd_fragments * self.mss
        self.cwnd_gain_probe = float(cwnd_gain)
        self.probe_gain = float(probe_gain)
        self.bw_window_rounds = int(bw_window_rounds)
        self.min_rtt_window_s = float(min_rtt_window_s)
        self.pacing_slack_s = float(pacing_slack_s)
        self.queue_target_s = float(queue_target_s)
        self._round_rtt_min = math.inf
        self.recent_rtt = math.inf  # smallest first-transmission RTT of the last round
        self.queue_high = False  # the last round's RTT says a queue above target stands
        self.queue_drains = 0  # rounds that started with queue_high (diagnostics)
        self.delivered = 0  # bytes acked (first ack of each transmission)
        self.lost = 0  # bytes declared lost by RACK (diagnostics)
        self.sent_bytes = 0  # every datagram put on the path to this peer (charge), retransmissions included
        # (ack time, send time, sent_bytes just after it left) of the newest first transmission
        # acked; None at the start of a flight (nothing acked since the path went idle)
        self.ref: tuple[float, float, int] | None = None
        self.app_limited = 1  # while > 0: samples of fragments sent before delivered passes it are app-limited
        self.inflight = 0  # bytes of the bulk lane sent, not acked, not declared lost
        self.round_count = 0
        self.next_round_delivered = 0
        self._bw_rounds: deque[tuple[int, float]] = deque()  # (round, max delivery-rate sample in it)
        self.max_delivery_rate = 0.0
        self.loss_rate = 0.0
        self.min_rtt = math.inf
        self.min_rtt_stamp = -math.inf
        self.state = STARTUP
        self.full_bw = 0.0
        self.full_bw_count = 0
        self.filled = False
        self.cycle_index = 0
        self.cycle_stamp = 0.0
        self.next_send_time = -math.inf
        self.rate_samples = 0
        self.ack_gap = 1.0  # EWMA of bulk fragments sent between two acks that newly ack some
        self._sent_since_ack = 0
        self._probe_rtt_min = math.inf
        self._probe_rtt_done: float | None = None
        self._probe_rtt_deadline = 0.0
        self.probe_rtt_count = 0

    # -- model outputs ------------------------------------------------------------------------
    @property
    def btl_bw(self) -> float:
        """Estimated bottleneck rate, bytes/s (the max filter of the rate samples)."""
        return self.max_delivery_rate

    @property
    def bdp(self) -> float:
        """Bottleneck rate x propagation round trip, bytes (0 before both are known)."""
        if self.max_delivery_rate <= 0 or not math.isfinite(self.min_rtt):
            return 0.0
        return self.btl_bw * self.min_rtt

    @property
    def pacing_gain(self) -> float:
        if self.state == STARTUP:
            return HIGH_GAIN
        if self.state == DRAIN:
            return 1.0 / HIGH_GAIN
        if self.state == PROBE_RTT:
            return 1.0
        if self.queue_high:
            return 2.0 - self.probe_gain  # drain a standing queue before anything else
        g = PROBE_BW_GAINS[self.cycle_index]
        return self.probe_gain if g > 1.0 else (2.0 - self.probe_gain if g < 1.0 else 1.0)

    @property
    def cwnd_gain(self) -> float:
        return HIGH_GAIN if self.state in (STARTUP, DRAIN) else self.cwnd_gain_probe

    @property
    def pacing_rate(self) -> float:
        """Bytes/s the bulk lane may send at (inf before the first rate sample); at least one
        fragment per min RTT, so that an estimate far too low can still be probed up."""
        if self.max_delivery_rate <= 0:
            return math.inf
        floor = self.mss / self.min_rtt if math.isfinite(self.min_rtt) and self.min_rtt > 0 else 0.0
        return max(self.pacing_gain * self.btl_bw, floor)

    @property
    def ack_clock_fragments(self) -> int:
        """Fragments that must be unconfirmed at once for the ack clock to survive the path's
        loss: with one useful ack per ``ack_gap`` fragments, a window of n sees none with
        probability (1 - 1/ack_gap)^n; n makes that 1 %. At 50 % loss each way (ack_gap ~ 4)
        that is 16, lossless 1. At most 64."""
        g = self.ack_gap
        if g <= 1.0 + 1e-9:
            return 1
        return min(64, math.ceil(math.log(0.01) / math.log(1.0 - 1.0 / g)))

    @property
    def cwnd(self) -> float:
        """Bytes the bulk lane may keep in flight (see the module doc)."""
        bdp = self.bdp
        if bdp <= 0:
            return float(max(self.initial_cwnd, self.ack_clock_fragments * self.mss))
        if self.state == PROBE_RTT:
            return max(float(self.mss), 0.5 * bdp)
        w = max(float(self.min_cwnd), self.cwnd_gain * bdp, bdp + self.ack_clock_fragments * self.mss)
        if self.state == STARTUP:
            w = max(w, float(self.initial_cwnd))
        return w

    def can_send(self, now: float, nbytes: int) -> bool:
        """May the bulk lane put ``nbytes`` more on the path now (window and pacing)?"""
        if self.inflight > 0 and self.inflight + nbytes > self.cwnd:
            return False
        return now >= self.next_send_time

    # -- events -------------------------------------------------------------------------------
    def charge(self, now: float, nbytes: int, poll_gap: float = 0.0) -> None:
        """A datagram of any kind went to this peer: it uses the pacing budget of the path.
        poll_gap: how long the endpoint goes between polls (seconds), so the credit kept
        covers it."""
        self.sent_bytes += nbytes
        rate = self.pacing_rate
        if math.isinf(rate):
            return
        # Credit left over from a coarse poll step (or idle time) is kept up to the slack, so a
        # sender polled every few ms still reaches the rate, and after idle sends a short burst.
        # (the poll-gap term is capped: one long stall of the caller must not turn into seconds
        # of unpaced credit)
        slack = max(self.pacing_slack_s, min(1.5 * poll_gap, 0.5), 2.0 * self.mss / rate)
        # The priority lane charges the pacer too (bulk yields), but its debt is capped at the
        # slack: a burst of small messages never holds the bulk lane for more than that.
        self.next_send_time = min(max(self.next_send_time, now - slack) + nbytes / rate, now + slack)

    def on_send(self, now: float, nbytes: int, in_window: bool = True) -> tuple:
        """A reliable fragment (new or retransmitted) leaves; returns its send snapshot.

        in_window=False: a priority-lane fragment. It is not counted in flight (a lost one
        would otherwise hold the bulk lane's window until its timeout), but its ack still
        counts as delivered: it crossed the same bottleneck."""
        if self.inflight <= 0 and in_window:
            self.ref = None  # a new flight after idle: idle time is no measure of the path
        ref = self.ref
        # Priority fragments go whenever a message is ready: what they show is how fast the
        # application was, so (as app-limited samples) they may raise the estimate, never lower it.
        snap = (self.delivered, ref[0] if ref else None, ref[1] if ref else None,
                self.app_limited > 0 or not in_window, self.sent_bytes + nbytes, ref[2] if ref else 0)
        if in_window:
            self.inflight += nbytes
            self._sent_since_ack += 1
        return snap

    def on_lost(self, nbytes: int) -> None:
        """RACK declared a bulk fragment lost."""
        self.inflight = max(0, self.inflight - nbytes)
        self.lost += nbytes
        self.loss_rate += LOSS_EWMA * (1.0 - self.loss_rate)

    def on_give_up(self, nbytes: int) -> None:
        """A fragment stops counting as in flight without a loss verdict (timed out, or its
        transfer ended)."""
        self.inflight = max(0, self.inflight - nbytes)

    def mark_app_limited(self) -> None:
        """The sender had no more bulk data to send although window and pacing allowed it."""
        self.app_limited = max(1, self.delivered + self.inflight)

    def on_ack(self, now: float, acked: list) -> None:
        """Fragments newly acked by one Ack: (nbytes, sent_at, snapshot, transmissions, lost_kind)
        each; lost_kind 0 = in flight, 1 = RACK had declared it lost, 2 = timed out, 3 = priority
        lane (never counted in flight)."""
        best = None
        rtt = math.inf
        if self._sent_since_ack and any(e[4] != 3 for e in acked):
            self.ack_gap = 0.875 * self.ack_gap + 0.125 * self._sent_since_ack
            self._sent_since_ack = 0
        for nbytes, sent_at, snap, transmissions, lost_kind in acked:
            if lost_kind == 0:
                self.inflight = max(0, self.inflight - nbytes)
            if lost_kind != 3:
                self.loss_rate -= LOSS_EWMA * self.loss_rate  # a bulk transmission that got through
            self.delivered += nbytes
            if transmissions == 1 and snap is not None:
                rtt = min(rtt, now - sent_at)
                if best is None or sent_at > best[1]:
                    best = (nbytes, sent_at, snap)
        if math.isfinite(rtt):
            self._round_rtt_min = min(self._round_rtt_min, rtt)
            if self.state == PROBE_RTT:
                self._probe_rtt_min = min(self._probe_rtt_min, rtt)
            if rtt <= self.min_rtt:
                self.min_rtt, self.min_rtt_stamp = rtt, now
        if self.app_limited and self.delivered > self.app_limited:
            self.app_limited = 0
        round_start = False
        sample_app_limited = True
        if best is not None:
            _, sent_at, snap = best
            if snap[SNAP_DELIVERED] >= self.next_round_delivered:
                self.next_round_delivered = self.delivered
                self.round_count += 1
                round_start = True
                self._end_round()
            self.ref = (now, sent_at, snap[SNAP_SENT])
            # Sent while draining a standing queue on purpose: below the path's rate by design,
            # so (as an app-limited sample) it may raise the estimate but not lower it.
            sample_app_limited = snap[SNAP_APP_LIMITED] or self.queue_high
            if snap[SNAP_REF_ACK_TIME] is None:
                interval = crossed = 0
            else:
                # P is the newest first transmission this ack covers, X the one acked newest when P
                # left. Everything sent after X up to P, lost or not, crossed the bottleneck (FIFO)
                # between their departures, which their acks' arrivals bracket; the send interval
                # guards against acks bunched up (as BBR's delivery-rate sample).
                interval = max(sent_at - snap[SNAP_REF_SENT_TIME], now - snap[SNAP_REF_ACK_TIME])
                crossed = snap[SNAP_SENT] - snap[SNAP_REF_SENT_BYTES]
            if interval >= self.min_rtt and crossed > 0:
                rate = crossed / interval
                if not sample_app_limited or rate > self.max_delivery_rate:
                    self.rate_samples += 1
                    self._add_bw_sample(rate)
        self._update_state(now, round_start, sample_app_limited)

    # -- internals ----------------------------------------------------------------------------
    def _end_round(self) -> None:
        """Delay guard, once per round trip: if even the smallest RTT of the last round stood more
        than the target above min RTT, a queue stands (the rate estimate is high: a max filter of
        noisy samples is biased up, and random loss makes them noisy), and PROBE_BW paces at the
        drain gain until it is gone. The target is max(queue_target_s, min RTT / 2)."""
        if math.isfinite(self._round_rtt_min):
            self.recent_rtt = self._round_rtt_min
        self._round_rtt_min = math.inf
        if math.isfinite(self.recent_rtt) and math.isfinite(self.min_rtt) and self.state == PROBE_BW:
            target = max(self.queue_target_s, 0.5 * self.min_rtt)
            self.queue_high = self.recent_rtt > self.min_rtt + target
            self.queue_drains += self.queue_high
        else:
            self.queue_high = False

    def _add_bw_sample(self, rate: float) -> None:
        r = self.round_count
        q = self._bw_rounds
        if q and q[-1][0] == r:
            if rate > q[-1][1]:
                q[-1] = (r, rate)
        else:
            q.append((r, rate))
        while q and q[0][0] <= r - self.bw_window_rounds:
            q.popleft()
        self.max_delivery_rate = max(v for _, v in q)

    def _update_state(self, now: float, round_start: bool, app_limited: bool) -> None:
        q = self._bw_rounds  # age the max filter on rounds that brought no sample too
        if q and q[0][0] <= self.round_count - self.bw_window_rounds:
            while q and q[0][0] <= self.round_count - self.bw_window_rounds:
                q.popleft()
            self.max_delivery_rate = max((v for _, v in q), default=self.max_delivery_rate)
        if self.state == STARTUP and round_start and not app_limited and self.max_delivery_rate > 0:
            bw = self.btl_bw
            if bw >= 1.25 * self.full_bw:
                self.full_bw, self.full_bw_count = bw, 0
            else:
                self.full_bw_count += 1
                if self.full_bw_count >= 3:
                    self.state, self.filled = DRAIN, True
        if self.state == DRAIN and self.inflight <= self.bdp:
            self._enter_probe_bw(now)
        if self.state == PROBE_BW:
            g = PROBE_BW_GAINS[self.cycle_index]
            # a phase lasts a min RTT, and at least two fragments' time at the phase's rate (a
            # slow link, or an estimate far too low, still gets to send at the probing rate)
            full = now - self.cycle_stamp > max(self.min_rtt, 2.0 * self.mss / self.pacing_rate)
            if full or (g < 1.0 and self.inflight <= self.bdp):
                self.cycle_index = (self.cycle_index + 1) % len(PROBE_BW_GAINS)
                self.cycle_stamp = now
        if self.state != PROBE_RTT and math.isfinite(self.min_rtt) \
                and now - self.min_rtt_stamp > self.min_rtt_window_s:
            self.state, self._probe_rtt_min, self._probe_rtt_done = PROBE_RTT, math.inf, None
            # On a lossy path the fragments counted in flight are often delivered with their acks
            # lost and can hold the drain for long: give up after this, keeping the old minimum.
            self._probe_rtt_deadline = now + max(1.0, 4.0 * self.min_rtt)
            self.queue_high = False
            self.probe_rtt_count += 1
        if self.state == PROBE_RTT:
            done = False
            if self._probe_rtt_done is None:
                if self.inflight <= self.cwnd:  # drained: only round trips measured from now count
                    self._probe_rtt_done = now + max(PROBE_RTT_S, 2.0 * self.min_rtt)
                    self._probe_rtt_min = math.inf
                elif now >= self._probe_rtt_deadline:
                    done = True
            elif now >= self._probe_rtt_done:
                if math.isfinite(self._probe_rtt_min):
                    self.min_rtt = self._probe_rtt_min  # may be larger: the path changed
                done = True
            if done:
                self.min_rtt_stamp = now
                if self.filled:
                    self._enter_probe_bw(now)
                else:
                    self.state = STARTUP

    def _enter_probe_bw(self, now: float) -> None:
        self.state, self.cycle_index, self.cycle_stamp = PROBE_BW, 0, now

    def snapshot(self) -> dict:
        """The model's current outputs (for logs, benchmarks and tests)."""
        return {"state": self.state, "btl_bw_Bps": self.btl_bw, "delivery_rate_Bps": self.max_delivery_rate,
                "loss_rate": self.loss_rate, "min_rtt_s": self.min_rtt, "cwnd_bytes": self.cwnd,
                "pacing_rate_Bps": self.pacing_rate, "inflight_bytes": self.inflight, "rounds": self.round_count,
                "rate_samples": self.rate_samples, "ack_gap": self.ack_gap, "probe_rtt": self.probe_rtt_count,
                "queue_drains": self.queue_drains, "recent_rtt_s": self.recent_rtt,
                "delivered_bytes": self.delivered, "lost_bytes": self.lost}
