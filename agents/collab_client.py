"""The agent's side of the collaboration protocol, and dynamic keyframing.

:class:`CollabClient` talks to the server over a ReliableEndpoint (any Channel): Init first
(intrinsics), then keyframe encodings (fixed-size descriptors only) and pose updates, and at
the end the submap, reliable and *resumable*: the upload's message id is persisted in
``state_path`` so that a restarted agent continues the same transfer (the server answers the
TransferQuery with the fragments it holds) instead of starting from zero. Encodings relayed by
the server (other agents' keyframes) come back from :meth:`CollabClient.step`. A Bye from the
server ends the session (another live agent has this id, this id's counters are ahead of this
process, or the server holds other bytes for this submap; docs/protocol.md, "Refusals"):
step() raises :class:`ServerRefusedError` and no upload counts as done.

:class:`DynamicKeyframing` is the paper's densification policy (sec. 3.3): incoming encodings
are matched against the agent's own recent frames (and each new frame against all incoming
encodings); a cosine similarity above ``threshold`` switches keyframe sampling to the dense
(s, k) for ``hold_frames`` frames, and one above ``strong_threshold`` also forces a keyframe.
The agent loop applies the advice through the keyframer hooks::

    dk = DynamicKeyframing(get_encoder("vlad"))
    for frame in seq.frames():
        apply_advice(agent, dk.on_frame(frame.rgb))
        agent.process(frame)
        if agent.records[-1].is_keyframe:
            client.send_encoding(frame.index, frame.t, dk.last_encoding)
        for enc in client.step():
            dk.on_remote_encoding(enc)

This module imports only cgsim (never the server package).
"""

from __future__ import annotations

import json
import logging
import os
import zlib
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from cgsim.comms import (
    MAX_AGENT_ID,
    MIN_AGENT_ID,
    SERVER_ID,
    Bye,
    DepthReply,
    DepthRequest,
    Heartbeat,
    Init,
    KeyframeEncoding,
    PoseUpdate,
    ReliableConfig,
    ReliableEndpoint,
    Submap,
    TransferStatus,
)
from cgsim.types import CameraIntrinsics

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_MATCH_THRESHOLD", "DEFAULT_STRONG_THRESHOLD", "CollabClient", "ClientState", "make_agent_endpoint", "DynamicKeyframing", "KeyframeAdvice",
           "ServerRefusedError", "apply_advice", "build_submap_message", "pose_to_wire", "run_collab_agent"]


class ServerRefusedError(RuntimeError):
    """The server ended this agent's session with a Bye. ``kind``: cgsim.comms.REFUSAL_ID_IN_USE
    (another live agent uses this id), REFUSAL_ID_STALE (this id was used earlier in the mission
    and this process's sequence numbers are behind), REFUSAL_SUBMAP_CONFLICT (the server holds
    other bytes for this agent's submap) or whatever a newer server says; ``detail``: its line
    for the user."""

    def __init__(self, reason: str) -> None:
        kind, sep, detail = reason.partition(": ")
        self.reason = reason
        self.kind, self.detail = (kind, detail) if sep else ("", reason)
        super().__init__(self.detail or "the server ended the session without a reason")


# --------------------------------------------------------------------------------------------
def _atomic_write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class ClientState:
    """What an agent persists to survive its own restart (JSON at ``path``).

    sequence / message-id *ceilings* (the restarted endpoint starts above anything it sent:
    otherwise the server's replay window would reject it) and the message id of each submap
    upload in progress, with the payload's size and CRC so a resume is only attempted for the
    very same bytes. Same scheme as server.store.CounterReservation (duplicated: agents never
    import the server package).
    """

    def __init__(self, path: str | Path | None, reserve: int = 1 << 20) -> None:
        self.path = None if path is None else Path(path)
        self.reserve = int(reserve)
        d = {}
        if self.path is not None and self.path.exists():
            try:
                d = json.loads(self.path.read_text())
            except ValueError as exc:
                raise ValueError(f"{self.path}: not a readable client state file ({exc})") from exc
        self.seq_ceiling = int(d.get("sequence_ceiling", 0))
        self.mid_ceiling = int(d.get("message_id_ceiling", 0))
        self.uploads: dict[str, dict] = dict(d.get("uploads", {}))

    def initial(self) -> tuple[int, int]:
        return self.seq_ceiling, self.mid_ceiling % (1 << 32)

    def save(self) -> None:
        if self.path is not None:
            _atomic_write_json(self.path, {"sequence_ceiling": self.seq_ceiling,
                                           "message_id_ceiling": self.mid_ceiling, "uploads": self.uploads})

    def check(self, next_sequence: int, next_message_id: int) -> None:
        half = self.reserve // 2
        if next_sequence + half < self.seq_ceiling and next_message_id + half < self.mid_ceiling:
            return
        self.seq_ceiling = max(self.seq_ceiling, next_sequence + self.reserve)
        self.mid_ceiling = max(self.mid_ceiling, next_message_id + self.reserve)
        self.save()


def make_agent_endpoint(agent_id: int, channel, key: bytes, clock, *, state_path: str | Path | None = None,
                        config: ReliableConfig | None = None, random_message_ids: bool = False) -> ReliableEndpoint:
    """An agent's ReliableEndpoint whose counters start above those of any previous run
    recorded in ``state_path`` (pass the same path to :class:`CollabClient`).

    random_message_ids: with nothing recorded, start the message ids at a random point of
    [0, 2^31) instead of 0 (separate processes: ``cgsim agent``). The server knows a transfer by
    (agent id, message id, fragment count) and remembers completed ones, so a second process
    started on the same agent id from 0 would be told "complete" for the first one's messages
    of the same size, a submap included, until the server notices the clash and refuses it.
    Sequence numbers still start at 0: a random start could jump the server's replay window
    past the other process and lock *it* out."""
    state = ClientState(state_path)
    seq, mid = state.initial()
    if random_message_ids and state.mid_ceiling == 0:
        import secrets

        mid = secrets.randbelow(1 << 31)  # leaves 2^31 ids before the 32-bit counter wraps
    return ReliableEndpoint(agent_id, channel, key, clock, config=config, initial_sequence=seq,
                            initial_message_id=mid)


def _counters(ep: ReliableEndpoint) -> tuple[int, int]:
    seq = int(ep.next_sequence)
    # No public accessor for the message-id counter in cgsim.comms yet; it never exceeds seq.
    return seq, int(getattr(ep, "_next_message_id", seq))


def pose_to_wire(T: np.ndarray) -> tuple[float, ...]:
    """4x4 T_submap_cam -> (tx, ty, tz, qw, qx, qy, qz), quaternion scalar-first."""
    from cgsim.geometry import rotmat_to_quat

    T = np.asarray(T, dtype=np.float64)
    q = np.asarray(rotmat_to_quat(T[:3, :3]), dtype=np.float64)
    return (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), *map(float, q))


# --------------------------------------------------------------------------------------------
class CollabClient:
    """One agent's protocol client (module docstring).

    agent_id: this agent's node id (0..31; must equal ``endpoint.node_id``). endpoint: a
    ReliableEndpoint (see :func:`make_agent_endpoint`). server_id: the server node (SERVER_ID, 32).
    state_path: JSON file for counters and resumable uploads (None: no restart support).
    heartbeat_interval_s: unreliable Heartbeat period (seconds of the endpoint's clock).
    connect_timeout_s: if no authenticated datagram came from the server this long after the
    Init, ``on_no_reply(seconds)`` is called once (without one: a log warning). None (the
    default, as in-process missions want): never.
    """

    def __init__(self, agent_id: int, endpoint: ReliableEndpoint, server_id: int = SERVER_ID, *,
                 state_path: str | Path | None = None, heartbeat_interval_s: float = 1.0,
                 max_queued: int = 10000, connect_timeout_s: float | None = None,
                 on_no_reply: Callable[[float], None] | None = None) -> None:
        if endpoint.node_id != agent_id:
            raise ValueError(f"agent_id {agent_id} does not match endpoint.node_id {endpoint.node_id}")
        if not MIN_AGENT_ID <= agent_id <= MAX_AGENT_ID:
            raise ValueError(f"agent_id: expected {MIN_AGENT_ID}..{MAX_AGENT_ID}, got {agent_id}")
        self.agent_id = agent_id
        self.endpoint = endpoint
        self.server_id = server_id
        self.clock = endpoint.clock
        self.state = ClientState(state_path)
        self.heartbeat_interval_s = float(heartbeat_interval_s)
        self.max_queued = int(max_queued)
        self._init: Init | None = None
        self._init_mid: int | None = None
        self.registered = False
        self._outbox: deque = deque()
        self._next_heartbeat = -np.inf
        self.remote: dict[tuple[int, int], KeyframeEncoding] = {}
        self.uploads: dict[int, int] = {}  # submap id -> message id
        self._upload_msgs: dict[int, Submap] = {}
        self.upload_retries = 0
        self.encodings_sent = 0
        self.poses_sent = 0  # PoseUpdates handed to the endpoint (unreliable: the link may lose some)
        self.dropped_queued = 0
        self.connect_timeout_s = connect_timeout_s
        self.on_no_reply = on_no_reply
        self._init_at: float | None = None
        self._no_reply_told = False
        self.refused: str | None = None  # the reason of the server's Bye, once it ended the session
        self.depth_replies: dict[int, DepthReply] = {}  # keyframe id -> the server's depth (depth on the server)
        self._depth_awaited: set[int] = set()  # ids asked for and not yet taken or given up
        self.depth_requests_sent = 0
        self.depth_replies_late = 0  # replies to a request given up on (dropped)
        self.state.check(*_counters(endpoint))

    # -- sending ---------------------------------------------------------------------------------
    def start(self, name: str, intrinsics: CameraIntrinsics, has_imu: bool = True,
              software_version: str = "cgsim") -> int:
        """Send Init (reliable). Other messages wait until the server acknowledged it."""
        self._init = Init(name, intrinsics, bool(has_imu), software_version)
        self._init_mid = self.endpoint.send(self._init, self.server_id)
        if self._init_at is None:
            self._init_at = self.clock()
        self.registered = False
        return self._init_mid

    @property
    def server_heard(self) -> bool:
        """Whether any authenticated datagram came from the server (an ack, a relay, a refusal)."""
        return self.server_id in self.endpoint.last_heard

    def _queue(self, msg) -> None:
        if len(self._outbox) >= self.max_queued:
            self._outbox.popleft()
            self.dropped_queued += 1
        self._outbox.append(msg)

    def request_depth(self, keyframe_id: int, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
        """Queue a keyframe image for the server's depth model (reliable); the reply arrives
        through :meth:`step` and is taken with :meth:`take_depth`. JPEG keeps the uplink small
        (a 160x120 frame is ~6 KB instead of ~35 KB as PNG)."""
        import cv2

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(np.asarray(rgb)[:, :, ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError(f"request_depth: keyframe {keyframe_id}: the image does not encode as JPEG")
        kid = int(keyframe_id)
        self.depth_replies.pop(kid, None)  # an old answer under the same id is not this one's
        self._depth_awaited.add(kid)
        self._queue(DepthRequest(kid, buf.tobytes()))
        self.depth_requests_sent += 1

    def take_depth(self, keyframe_id: int) -> DepthReply | None:
        """The server's depth for ``keyframe_id`` once it arrived (removed from the client), else None."""
        rep = self.depth_replies.pop(int(keyframe_id), None)
        if rep is not None:
            self._depth_awaited.discard(int(keyframe_id))
        return rep

    def forget_depth(self, keyframe_id: int) -> None:
        """Give up on a request: a reply that still comes is dropped (and counted), not kept."""
        self._depth_awaited.discard(int(keyframe_id))
        self.depth_replies.pop(int(keyframe_id), None)

    def send_encoding(self, keyframe_id: int, timestamp: float, descriptor: np.ndarray,
                      quantization: str = "int8") -> None:
        """Queue a keyframe's descriptor [D] (fixed size; L2-normalised on construction).

        int8 by default: 996 B instead of 1968 B for the 976-d VLAD v3 vector, one datagram
        instead of two, and the same place-recognition precision to three decimals
        (docs/place_recognition.md)."""
        self._queue(KeyframeEncoding(self.agent_id, int(keyframe_id), float(timestamp),
                                     np.asarray(descriptor, dtype=np.float32), quantization))

    def send_pose(self, submap_id: int, keyframe_id: int, timestamp: float, T_submap_cam: np.ndarray) -> None:
        """A refined keyframe pose [4, 4] in the submap frame (unreliable: the next one supersedes it)."""
        msg = PoseUpdate(int(submap_id), int(keyframe_id), float(timestamp), pose_to_wire(T_submap_cam))
        if self.registered:
            self.endpoint.send(msg, self.server_id)
            self.poses_sent += 1
        else:
            self._queue(msg)

    def upload_submap(self, submap: Submap) -> int:
        """Send the final submap, reliably; resumes an earlier upload of the same bytes.

        If ``state_path`` records an upload of this submap id with the same size and CRC (the
        agent restarted mid-upload), the same message id is reused with ``resume=True``: the
        server reports what it holds and only the missing fragments are sent.
        """
        payload = submap.encode()
        crc = zlib.crc32(payload)
        sid = str(int(submap.submap_id))
        prev = self.state.uploads.get(sid)
        if prev and prev.get("nbytes") == len(payload) and prev.get("crc32") == crc:
            mid = self.endpoint.send(submap, self.server_id, message_id=int(prev["message_id"]), resume=True)
            log.info("agent %d: resuming upload of submap %s (message %d)", self.agent_id, sid, mid)
        else:
            mid = self.endpoint.send(submap, self.server_id)
            self.state.uploads[sid] = {"message_id": mid, "nbytes": len(payload), "crc32": crc}
            self.state.save()
        self.uploads[int(submap.submap_id)] = mid
        self._upload_msgs[int(submap.submap_id)] = submap
        return mid

    def upload_status(self, submap_id: int) -> TransferStatus | None:
        mid = self.uploads.get(int(submap_id))
        return None if mid is None else self.endpoint.transfer_status(mid, self.server_id)

    def upload_done(self, submap_id: int) -> bool:
        """True once the server reported *this* upload (its message id and fragment count) complete.
        A server refuses a submap it holds other bytes for by never reporting it complete; and
        after the server ended the session (``refused``) nothing counts as uploaded."""
        st = self.upload_status(submap_id)
        done = st is not None and st.state == "done" and self.refused is None
        if done and str(int(submap_id)) in self.state.uploads:
            del self.state.uploads[str(int(submap_id))]
            self.state.save()
        return done

    def bye(self, reason: str = "mission complete") -> int:
        return self.endpoint.send(Bye(reason), self.server_id)

    @property
    def queued(self) -> int:
        return len(self._outbox)

    @property
    def idle(self) -> bool:
        """Registered, nothing queued and no reliable transfer (encoding, submap, Bye) pending."""
        return self.registered and not self._outbox and self.endpoint.pending_transfers == 0

    # -- the loop --------------------------------------------------------------------------------
    def step(self) -> list[KeyframeEncoding]:
        """Poll the endpoint, send what is due; returns remote encodings that are new.

        Raises ServerRefusedError once the server ended the session (and on every call after)."""
        if self.refused is not None:
            raise ServerRefusedError(self.refused)
        ep = self.endpoint
        now = self.clock()
        new: list[KeyframeEncoding] = []
        for r in ep.poll():
            m = r.message
            if isinstance(m, KeyframeEncoding) and r.src == self.server_id:
                key = (int(m.agent_id), int(m.keyframe_id))
                if m.agent_id != self.agent_id and key not in self.remote:
                    self.remote[key] = m
                    new.append(m)
                # The server relays encodings only to agents it has registered: our Init
                # arrived even if its Ack is still lost (at 50 % loss that can take seconds).
                self.registered = self.registered or self._init_mid is not None
            elif isinstance(m, Bye) and r.src == self.server_id:
                self.refused = m.reason or "the server ended the session"
            elif isinstance(m, DepthReply) and r.src == self.server_id:
                if int(m.keyframe_id) in self._depth_awaited:
                    self.depth_replies[int(m.keyframe_id)] = m
                else:
                    self.depth_replies_late += 1
        if self.refused is not None:
            log.info("agent %d: the server ended the session: %s", self.agent_id, self.refused)
            for mid in list(self.uploads.values()):
                ep.cancel(mid, self.server_id)  # nothing more to send: the caller is told to stop
            if self.state.uploads:
                # a refused upload must not be resumed by a rerun with this state file: the server
                # answers nothing for a message it refused, and the rerun would wait out its timeout
                self.state.uploads.clear()
                self.state.save()
            raise ServerRefusedError(self.refused)
        if (not self._no_reply_told and self._init_at is not None and self.connect_timeout_s is not None
                and not self.server_heard and now - self._init_at >= self.connect_timeout_s):
            self._no_reply_told = True  # once: a server that comes up late is still welcome
            if self.on_no_reply is not None:
                self.on_no_reply(now - self._init_at)
            else:
                log.warning("agent %d: no authenticated reply from the server %.1f s after the Init (no server "
                            "there, or one with a different mission key)", self.agent_id, now - self._init_at)
        if self._init_mid is not None and not self.registered:
            st = ep.transfer_status(self._init_mid, self.server_id)
            if st is not None and st.state == "done":
                self.registered = True
            elif st is None or st.state == "failed":
                self._init_mid = ep.send(self._init, self.server_id)  # the server was away: again
        if self.registered:
            while self._outbox:
                msg = self._outbox[0]
                try:
                    ep.send(msg, self.server_id)
                except Exception as exc:  # QueueFullError: too many transfers; try next step
                    log.debug("send deferred: %s", exc)
                    break
                self._outbox.popleft()
                if isinstance(msg, KeyframeEncoding):
                    self.encodings_sent += 1
                elif isinstance(msg, PoseUpdate):
                    self.poses_sent += 1
        for sid, mid in list(self.uploads.items()):
            st = ep.transfer_status(mid, self.server_id)
            if st is not None and st.state == "failed" and sid in self._upload_msgs:
                # Stalled (server away, or it lost fragments it had acked): ask again what the
                # server holds and send the rest, under the same message id.
                ep.send(self._upload_msgs[sid], self.server_id, message_id=mid, resume=True)
                self.upload_retries += 1
            elif st is not None and st.state == "done":
                self._upload_msgs.pop(sid, None)
        if now >= self._next_heartbeat:
            ep.send(Heartbeat(float(now)), self.server_id)
            self._next_heartbeat = now + self.heartbeat_interval_s
        self.state.check(*_counters(ep))
        return new


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class KeyframeAdvice:
    """What the keyframer should do for the next frame: force a keyframe, use (s, k).

    score: the best cosine similarity behind the advice (nan when nothing was compared).
    """

    force: bool
    s: int
    k: int
    score: float = float("nan")


# Operating point of the default VLAD v3 encoder (docs/place_recognition.md): cosine 0.20 is
# precision 0.87 / recall 0.59 on the held-out design apartments, 0.30 is P* >= 0.97. The
# whitened v3 similarities sit lower than v2's, so v2's 0.5 would almost never fire.
DEFAULT_MATCH_THRESHOLD = 0.20
DEFAULT_STRONG_THRESHOLD = 0.30


class DynamicKeyframing:
    """Densify keyframes where another agent has been (module docstring).

    encoder: has ``encode(rgb) -> [D] float32`` (cgsim.models.encoder). threshold: cosine
    similarity that counts as overlap; strong_threshold: forces a keyframe (None: the larger
    of DEFAULT_STRONG_THRESHOLD and threshold + 0.1 (1 - threshold)). base / dense: (s, k) outside / inside overlap regions (paper
    defaults 2, 5; dense 1, 2). hold_frames: frames the dense setting lasts after the last
    match. history: own recent frame encodings kept for matching new remote encodings.
    encode_every: encode one frame in this many (the encoder is the costly part).
    force_cooldown: frames between two forced keyframes.
    """

    def __init__(self, encoder, threshold: float = DEFAULT_MATCH_THRESHOLD, *,
                 strong_threshold: float | None = None,
                 base: tuple[int, int] = (2, 5), dense: tuple[int, int] = (1, 2), hold_frames: int = 30,
                 history: int = 32, encode_every: int = 1, force_cooldown: int | None = None,
                 max_remote: int = 100_000) -> None:
        if not -1.0 <= threshold <= 1.0:
            raise ValueError(f"threshold: expected a cosine similarity in [-1, 1], got {threshold}")
        strong = (max(DEFAULT_STRONG_THRESHOLD, threshold + 0.1 * (1.0 - threshold))
                  if strong_threshold is None else float(strong_threshold))
        if strong < threshold:
            raise ValueError(f"strong_threshold {strong} must be >= threshold {threshold}")
        for name, (s, k) in (("base", base), ("dense", dense)):
            if not 1 <= s <= k:
                raise ValueError(f"{name}: need 1 <= s <= k, got {(s, k)}")
        if hold_frames < 0 or history < 1 or encode_every < 1:
            raise ValueError("hold_frames >= 0, history >= 1, encode_every >= 1")
        self.encoder = encoder
        self.threshold, self.strong_threshold = float(threshold), strong
        self.base, self.dense = tuple(base), tuple(dense)
        self.hold_frames, self.encode_every = int(hold_frames), int(encode_every)
        self.force_cooldown = dense[1] if force_cooldown is None else int(force_cooldown)
        self.max_remote = int(max_remote)
        self._own: deque = deque(maxlen=int(history))
        self._remote: list[np.ndarray] = []
        self._remote_ids: list[tuple[int, int]] = []
        self._R: np.ndarray | None = None
        self._frame = -1
        self._dense_until = -1
        self._last_force = -10**9
        self._pending_force = False
        self.last_encoding: np.ndarray | None = None
        self.last_score = float("nan")
        self.matches = 0
        self.forced = 0

    @staticmethod
    def _unit(v) -> np.ndarray:
        v = np.asarray(getattr(v, "descriptor", v), dtype=np.float32).reshape(-1)
        n = float(np.linalg.norm(v))
        if not np.isfinite(n) or n == 0.0:
            raise ValueError("encoding: zero or non-finite vector")
        return v / n

    def _match(self, score: float) -> None:
        if score >= self.threshold:
            self.matches += 1
            self._dense_until = max(self._dense_until, self._frame + self.hold_frames)
            if score >= self.strong_threshold:
                self._pending_force = True

    def on_remote_encoding(self, enc) -> float:
        """Add a remote encoding (KeyframeEncoding or [D] array); match it against own recent
        frames. Returns the best similarity with them (nan if none or dims differ)."""
        v = self._unit(enc)
        if len(self._remote) >= self.max_remote:
            self._remote.pop(0)
            self._remote_ids.pop(0)
        self._remote.append(v)
        self._remote_ids.append((int(getattr(enc, "agent_id", -1)), int(getattr(enc, "keyframe_id", -1))))
        self._R = None
        own = [o for o in self._own if o.shape == v.shape]
        if not own:
            return float("nan")
        score = float(np.max(np.stack(own) @ v))
        self._match(score)
        return score

    def _remote_matrix(self, dim: int) -> np.ndarray | None:
        if self._R is None:
            rows = [r for r in self._remote if r.shape[0] == dim]
            self._R = np.stack(rows) if rows else np.zeros((0, dim), dtype=np.float32)
        return self._R if self._R.shape[1] == dim else None

    def on_frame(self, rgb: np.ndarray) -> KeyframeAdvice:
        """Encode the frame (every ``encode_every``-th), match it, and advise the keyframer."""
        self._frame += 1
        if self._frame % self.encode_every == 0:
            v = self._unit(self.encoder.encode(rgb))
            self.last_encoding = v
            self._own.append(v)
            R = self._remote_matrix(v.shape[0])
            if R is not None and len(R):
                self.last_score = float(np.max(R @ v))
                self._match(self.last_score)
            else:
                self.last_score = float("nan")
        force = False
        if self._pending_force and self._frame - self._last_force >= self.force_cooldown:
            force = True
            self._last_force = self._frame
            self.forced += 1
        self._pending_force = False
        s, k = self.dense if self._frame <= self._dense_until else self.base
        return KeyframeAdvice(force, int(s), int(k), self.last_score)

    def encoding_for_keyframe(self, rgb: np.ndarray) -> np.ndarray:
        """The encoding to send for a keyframe: this frame's if it was just encoded, else a fresh one."""
        if self.last_encoding is not None and self._frame % self.encode_every == 0:
            return self.last_encoding
        return self._unit(self.encoder.encode(rgb))


def apply_advice(agent, advice: KeyframeAdvice) -> None:
    """Apply advice through the keyframer hooks (``set_density`` / ``force_keyframe``) of a
    SlamAgent or Keyframer; density is only set when it changes."""
    cur = getattr(getattr(agent, "keyframer", agent), "min_interval", None), \
        getattr(getattr(agent, "keyframer", agent), "max_interval", None)
    if cur != (advice.s, advice.k):
        agent.set_density(advice.s, advice.k)
    if advice.force:
        agent.force_keyframe()


def build_submap_message(agent_id: int, submap_id: int, intrinsics: CameraIntrinsics, gmap,
                         keyframe_rgbs: list[np.ndarray], T_submap_cam: np.ndarray, timestamps: np.ndarray,
                         encodings: np.ndarray | None = None, jpeg_quality: int = 90) -> Submap:
    """A comms Submap from an agent's final state: Gaussians (compact format), keyframe images
    (JPEG), poses [K, 4, 4] T_submap_cam, timestamps [K] s, encodings [K, D] (or none: D = 0)."""
    import cv2

    from cgsim.splat.compact import encode_compact

    imgs = []
    for i, rgb in enumerate(keyframe_rgbs):
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR),
                               [int(cv2.IMWRITE_JPEG_QUALITY), int(jpeg_quality)])
        if not ok:
            raise ValueError(f"build_submap_message: keyframe image {i} could not be JPEG-encoded")
        imgs.append(buf.tobytes())
    k = len(imgs)
    enc = np.zeros((k, 0), dtype=np.float16) if encodings is None else np.asarray(encodings, dtype=np.float16)
    return Submap(int(agent_id), int(submap_id), encode_compact(gmap), tuple(imgs),
                  np.asarray(T_submap_cam, dtype=np.float32).reshape(k, 4, 4),
                  np.asarray(timestamps, dtype=np.float64).reshape(k), intrinsics, enc)


def run_collab_agent(dataset_dir: str | Path, client: CollabClient, out_dir: str | Path | None = None, *,
                     config=None, depth_model: str | None = None, encoder: str = "vlad",
                     match_threshold: float = DEFAULT_MATCH_THRESHOLD, max_frames: int | None = None, submap_id: int = 0,
                     upload_timeout_s: float = 120.0, progress: bool = False, depth_on_server: bool = False,
                     depth_timeout_s: float = 5.0) -> dict:
    """One SLAM agent on a dataset folder, collaborating through ``client`` (this sends the Init,
    with the dataset's intrinsics). Per frame: dynamic-keyframing advice -> SlamAgent.process -> the new
    keyframe's encoding to the server -> poll for remote encodings. At the end the submap is
    uploaded (reliable, resumable) and the call waits for it (bounded), then says Bye.
    ``depth_on_server``: keyframe depth comes from the server (agents/server_depth.py), the
    agent's own model answering after ``depth_timeout_s`` without a reply.
    Returns a small summary dict (also ``out_dir/collab.json`` when given).
    """
    import time

    from cgsim.datasets import load_sequence
    from cgsim.models.depth import depth_model_from_config
    from cgsim.models.encoder import get_encoder

    from .agent import SlamAgent
    from .config import SlamConfig

    cfg = config or SlamConfig()
    if depth_model is not None:  # None: the config's depth.model
        cfg = cfg.replace(depth={"model": depth_model})
    seq = load_sequence(dataset_dir)
    model = depth_model_from_config(cfg.depth)
    enc = get_encoder(encoder)
    dk = DynamicKeyframing(enc, match_threshold, base=(cfg.keyframe.min_interval, cfg.keyframe.max_interval))
    agent_depth = model
    if depth_on_server:
        from .server_depth import ServerDepth

        def pump() -> None:  # a live socket: poll it while the reply travels
            for e in client.step():
                dk.on_remote_encoding(e)
            time.sleep(0.001)

        agent_depth = ServerDepth(client, pump, fallback=model, timeout_s=depth_timeout_s)
    agent = SlamAgent(cfg, seq.intrinsics, seq.T_cam_imu, agent_depth)
    name = f"agent_{client.agent_id}"
    client.start(name, seq.intrinsics, has_imu=True, software_version="cgsim")
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    kf_enc: dict[int, np.ndarray] = {}
    refused: ServerRefusedError | None = None
    done, finished, submap_bytes = False, False, 0
    try:
        for i in range(n):
            frame = seq.frame(i)
            apply_advice(agent, dk.on_frame(frame.rgb))
            if depth_on_server:
                agent_depth.frame_index = frame.index  # the request's keyframe id: the dataset frame
            gt = seq.ground_truth(i) if model.uses_ground_truth else None
            T = agent.process(frame, gt)
            if agent.records[-1].is_keyframe:
                v = dk.encoding_for_keyframe(frame.rgb)
                kf_enc[frame.index] = v
                client.send_encoding(frame.index, float(frame.t), v)
                client.send_pose(submap_id, frame.index, float(frame.t), T)
            for e in client.step():
                dk.on_remote_encoding(e)
            if progress:
                print(f"\rframe {i + 1}/{n} kf={len(agent.mapper.keyframes)} remote={len(client.remote)}", end="",
                      flush=True)
        agent.finish()
        finished = True
        kfs = agent.keyframes
        msg = build_submap_message(client.agent_id, submap_id, seq.intrinsics, agent.gmap, [k.rgb for k in kfs],
                                   np.stack([k.T_world_cam for k in kfs]), np.array([k.t for k in kfs]),
                                   np.stack([kf_enc.get(k.index, dk.encoding_for_keyframe(k.rgb)) for k in kfs]))
        submap_bytes = len(msg.encode())
        client.upload_submap(msg)
        t_end = time.monotonic() + upload_timeout_s
        while not client.upload_done(submap_id) and time.monotonic() < t_end:
            client.step()  # a stalled upload is resumed by the client itself
            time.sleep(0.002)
        done = client.upload_done(submap_id)
        client.bye("mission complete" if done else "upload incomplete")
        t_bye = time.monotonic() + 2.0
        while client.endpoint.pending_transfers and time.monotonic() < t_bye:
            client.step()
            time.sleep(0.005)
    except ServerRefusedError as exc:
        # the run's own results are still the user's: written below, then the refusal goes up
        refused = exc
    summary = {"agent_id": client.agent_id, "frames": len(agent.records), "keyframes": len(agent.keyframes),
               "remote_encodings": len(client.remote), "dynamic_matches": dk.matches,
               "forced_keyframes": dk.forced, "submap_bytes": submap_bytes, "uploaded": done and refused is None,
               **(agent_depth.stats() if depth_on_server else {})}
    if refused is not None:
        summary["refused"] = refused.reason
    if out_dir is not None and agent.records:
        from .runner import write_slam_outputs

        if not finished:
            agent.finish()
        out = Path(out_dir)
        # trajectory.txt, keyframes.txt, map.ply, metrics.json as cgsim slam writes them (cgsim eval OUT)
        write_slam_outputs(out, agent, seq, dataset_dir, model)
        (out / "collab.json").write_text(json.dumps(summary, indent=2))
    if refused is not None:
        raise refused
    return summary
