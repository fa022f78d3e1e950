"""The FRI 1.x client: a ``robot.backend.Backend`` that drives a KUKA LWR4+ in Cartesian impedance.

The controller (KRC) is the active side: every cycle it sends a measurement
datagram and expects one command datagram back, to the source address, within
the cycle. ``tick`` waits for the next valid measurement, ``read`` reports it,
``send`` answers it. The robot runs its Cartesian impedance controller with zero
stiffness and the configured damping; the project's primitive ``F = K (x* - x)``
is sent as the additional TCP wrench, and the commanded frame always mirrors the
measured one so that switching to command mode and holding are bumpless.

Safety rules (the client never trusts the link, nor anyone else on the network):

- The client binds the interface and port it is given and talks to one controller:
  the ``peer`` it was given, or else the source ``(host, port)`` of the first valid
  measurement, which it locks onto (logged once). Datagrams from any other source
  are counted (``stats.foreign``) and ignored; commands go to the controller only.
  Without ``peer`` whoever sends first is the controller: on a shared network give it.
- A malformed datagram (size, id, length field, non-finite value) is counted and
  never answered; so are duplicated and late (older sequence number) ones.
- The wrench is passed on only while the interface is in CMD, quality is at least
  ``min_quality``, drives are powered without error, the controller is in
  Cartesian impedance, and force is enabled (below). Otherwise the command holds:
  zero added wrench, measured frame. A single lost measurement does not hold: the
  answer is computed from the fresh measurement that follows it, and a cycle
  without force in contact makes the tool bounce (with 5 % of the datagrams lost
  each way, holding on every gap failed one in three valley runs; passing the
  wrench on, none of eight).
- After ``max_misses`` consecutive missed measurements (a sequence gap, or
  silence longer than ``max_misses`` cycles) force is disabled until
  ``recovery_cycles`` consecutive measurements arrive without a gap.
- A controller that restarted its counter (only older datagrams for ``max_misses``
  cycles) is followed from its next datagram, with force disabled as above.
- The wrench is clamped to ``max_force`` (norm of the force) and ``max_torque``.
- With ``limits``, every accepted measurement passes
  :meth:`robot.safety.SafetyLimits.implausible` (finite, inside the workspace box, no
  jump faster than the speed limit, force and torque below their peak limits) before
  anyone can act on it. An implausible one is answered at once, in its own cycle, by
  a hold that mirrors the last *plausible* frame (never the implausible one; with no
  plausible frame yet it is not answered at all), and the link ends as a safety stop:
  ``tick`` hands that measurement out once, so the caller sees why, and then returns
  ``False`` with ``ending`` saying so. One sample is enough: FRI's datagrams pass the
  UDP checksum and the decoder's checks, so an implausible one means a broken sensor,
  a broken controller or a forged sender, and none of them is safe to follow for a
  few cycles more while counting.
- ``close`` leaves the arm holding: if the last command carried a wrench, it first
  answers the next measurement (waiting at most ``max_misses + 1`` cycles, and 0.2 s) with a hold
  (not after a silence: no measurement is coming; the KRC leaves command mode itself).
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from robot.backend import Ending, RobotReading
from robot.fri.datagrams import (
    CARTESIAN_IMPEDANCE_FLAGS,
    SEQUENCE_MODULUS,
    CommandDatagram,
    FriControl,
    FriQuality,
    FriState,
    MalformedDatagram,
    MeasurementDatagram,
    frame_to_pose,
    sequence_distance,
    wrench_from_fri,
    wrench_to_fri,
)
from robot.safety import SafetyLimits

DEFAULT_PORT = 49938
_RECEIVE_BUFFER = 2048
_POLL_INTERVAL = 0.02
# Longest wait of close() for a measurement to answer with the final hold: at least two cycles of
# the slowest FRI rate (100 ms), twenty of the usual 10 ms.
_FINAL_HOLD_WAIT = 0.2

logger = logging.getLogger(__name__)


@dataclass
class LinkStats:
    """Counters of what the client saw on the link; all start at zero.

    Attributes:
        received: datagrams read from the socket.
        accepted: measurements handed to the caller by ``tick``.
        malformed: rejected by validation (reasons counted in ``malformed_reasons``).
        duplicated: same sequence number as the newest accepted one.
        late: older than the newest accepted one (late or reordered).
        skipped: valid but superseded by a newer queued measurement before ``tick`` ran.
        missed: sequence numbers jumped over at acceptance (lost, malformed or arriving late).
        link_losses: times force was disabled for consecutive misses or silence.
        resyncs: times the sequence tracking restarted because for ``max_misses`` cycles only
            older datagrams arrived (a controller that restarted its counter).
        commands: command datagrams sent.
        force_commands: commands that carried the caller's wrench.
        hold_commands: commands that held (zero wrench, measured frame).
        clamped: wrenches reduced to the force/torque limits.
        send_errors: ``sendto`` failures.
        unanswerable_sends: ``send`` calls with no unanswered measurement.
        foreign: datagrams from a source other than the controller (ignored).
        implausible: measurements that failed the plausibility checks (at most one: it ends the link).
    """

    received: int = 0
    accepted: int = 0
    malformed: int = 0
    duplicated: int = 0
    late: int = 0
    skipped: int = 0
    missed: int = 0
    link_losses: int = 0
    resyncs: int = 0
    commands: int = 0
    force_commands: int = 0
    hold_commands: int = 0
    clamped: int = 0
    send_errors: int = 0
    unanswerable_sends: int = 0
    foreign: int = 0
    implausible: int = 0
    malformed_reasons: dict[str, int] = field(default_factory=dict)


class FRIBackend:
    """FRI 1.x client on a UDP port, implementing ``robot.backend.Backend``.

    Args:
        port: UDP port to bind (the KRC's ``FRISOCK``); 0 picks a free one (see ``address``).
        host: interface to bind, ``"0.0.0.0"`` for a real robot, ``"127.0.0.1"`` for the fake.
        timeout: seconds of silence after which ``tick`` returns ``False``.
        max_misses: consecutive missed measurements that disable force.
        recovery_cycles: consecutive gap-free measurements needed to enable force again
            (also needed at start-up).
        cart_damping: normalised Cartesian damping sent to the controller, scalar or ``(6,)``
            ordered ``(x, y, z, a=Rz, b=Ry, c=Rx)``; the Cartesian stiffness is always 0.
        max_force: limit on the norm of the commanded force, N.
        max_torque: limit on the norm of the commanded torque, N m.
        min_quality: least ``FriQuality`` at which the wrench is passed on.
        nominal_period: control period assumed until the first measurement states it, s.
        first_sequence: the client's counter before its first command (the first one sends +1).
        peer: the controller's address: a host (IP address; any source port, locked at the
            first valid measurement) or ``(host, port)``; ``None`` locks onto the source of
            the first valid measurement.
        limits: plausibility limits every measurement must pass (see the module docstring);
            ``None`` checks only what the decoder checks.

    Attributes:
        krl_real, krl_int, krl_bool: ``(16,)``, ``(16,)`` and a 16-bit mask sent in every command
            (KRL ``$FRI_FRM_REA/INT/BOOL``); the controller's side is in ``measurement``.
        stats: a ``LinkStats`` of everything seen so far.
        ending: ``(Ending, sentence)`` when the last ``tick`` returned ``False`` (silence, ``stop()``,
            ``close()``), or since an implausible measurement (which ends the link for good), else ``None``.
    """

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        host: str = "0.0.0.0",
        timeout: float = 0.5,
        max_misses: int = 3,
        recovery_cycles: int = 10,
        cart_damping: float | np.ndarray = 0.7,
        max_force: float = 50.0,
        max_torque: float = 5.0,
        min_quality: int = FriQuality.GOOD,
        nominal_period: float = 0.01,
        first_sequence: int = 0,
        peer: str | tuple[str, int] | None = None,
        limits: SafetyLimits | None = None,
    ) -> None:
        try:
            damping = np.broadcast_to(np.asarray(cart_damping, dtype=np.float64), (6,)).copy()
        except ValueError:
            raise ValueError(f"FRIBackend: cart_damping must be a scalar or (6,), got {cart_damping!r}") from None
        checks = {
            "timeout": timeout > 0,
            "max_misses": max_misses >= 1,
            "recovery_cycles": recovery_cycles >= 1,
            "cart_damping": bool(np.all((damping >= 0) & (damping <= 1))),
            "max_force": max_force >= 0,
            "max_torque": max_torque >= 0,
            "nominal_period": nominal_period > 0,
            "first_sequence": 0 <= first_sequence < SEQUENCE_MODULUS,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"FRIBackend: invalid {', '.join(bad)} (timeout/periods > 0, misses and cycles >= 1, "
                             "damping in [0, 1], limits >= 0, first_sequence in [0, 65535])")
        self.timeout = timeout
        self.max_misses = max_misses
        self.recovery_cycles = recovery_cycles
        self.cart_damping = damping
        self.max_force = max_force
        self.max_torque = max_torque
        self.min_quality = int(min_quality)
        self.krl_real = np.zeros(16)
        self.krl_int = np.zeros(16, dtype=np.int64)
        self.krl_bool = 0
        self.stats = LinkStats()
        self._nominal_period = nominal_period
        self._sequence = first_sequence
        self.limits = limits
        self.ending: tuple[Ending, str] | None = None
        self._peer: tuple[str, int] | None = tuple(peer) if isinstance(peer, (tuple, list)) else None
        self._peer_host: str | None = peer if isinstance(peer, str) else (None if self._peer is None else self._peer[0])
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind((host, port))
        except OSError as error:
            self._socket.close()
            raise OSError(f"FRIBackend: cannot bind UDP {host}:{port}: {error}") from error
        self._socket.setblocking(False)
        self._stop = threading.Event()
        self._closed = False
        self._measurement: MeasurementDatagram | None = None
        self._plausible: tuple[MeasurementDatagram, RobotReading] | None = None
        self._pending = False
        self._owes_hold = False
        self._newest_seq: int | None = None
        self._late_since_accept = 0
        self._last_accept_time: float | None = None
        self._first_timestamp: float | None = None
        self._force_enabled = False
        self._healthy_run = 0

    # -- Backend protocol -------------------------------------------------------------

    @property
    def control_period(self) -> float:
        """The controller's measurement period from the latest datagram (nominal before any), s."""
        if self._measurement is None or self._measurement.desired_msr_sample_time <= 0:
            return self._nominal_period
        return self._measurement.desired_msr_sample_time

    def tick(self) -> bool:
        """Wait for the next valid measurement; ``False`` after ``timeout`` s of silence, ``stop()``,
        ``close()`` or an implausible measurement (see ``ending``)."""
        if self.ending is not None and self.ending[0] is Ending.SAFETY:
            return False  # an implausible measurement ended the link for good
        self.ending = None
        if self._closed:
            self.ending = (Ending.ENDED, "FRI client closed")
            return False
        start = time.perf_counter()
        deadline = start + self.timeout
        while not self._stop.is_set():
            now = time.perf_counter()
            if now >= deadline:
                self._lose_link(f"no valid measurement for {self.timeout:g} s")
                self.ending = (Ending.SILENCE, f"link silent: no valid measurement for {self.timeout:g} s")
                return False
            silence_limit = None
            if self._last_accept_time is not None:
                silence_limit = self._last_accept_time + self.max_misses * self.control_period
                if now >= silence_limit:
                    self._lose_link(f"no new measurement for {self.max_misses} cycles")
                    silence_limit = None
            wake = min(deadline, silence_limit) if silence_limit is not None else deadline
            readable, _, _ = select.select([self._socket], [], [], min(wake - now, _POLL_INTERVAL))
            if readable and self._receive_all():
                return True
        self.ending = (Ending.STOPPED, "stopped")
        return False

    def read(self) -> RobotReading:
        """The latest accepted measurement: measured frame, estimated external TCP wrench, interface time."""
        if self._measurement is None:
            raise RuntimeError("FRIBackend.read: no measurement yet; call tick() first")
        return self._reading(self._measurement)

    def send(self, wrench: np.ndarray) -> None:
        """Answer the latest measurement with ``wrench`` ``(6,)`` (fx, fy, fz, tx, ty, tz) as addTcpFT.

        The wrench is clamped and passed on only when commanding is allowed (see the
        module docstring); otherwise the answer holds. A second call for the same
        measurement is ignored (counted). A non-finite wrench is answered with a hold
        and then raises ``ValueError``.
        """
        wrench = np.asarray(wrench, dtype=np.float64)
        if wrench.shape != (6,):
            raise ValueError(f"FRIBackend.send: wrench shape {wrench.shape}, expected (6,)")
        if not self._pending:
            self.stats.unanswerable_sends += 1
            return
        finite = bool(np.isfinite(wrench).all())
        if finite and self.commanding:
            self._answer(self._clamp(wrench))
            self.stats.force_commands += 1
        else:
            self._answer(np.zeros(6))
            self.stats.hold_commands += 1
        if not finite:
            raise ValueError(f"FRIBackend.send: non-finite wrench {wrench}; answered with a hold")

    def close(self) -> None:
        """Leave the arm holding (see the module docstring), release the UDP socket; ``tick`` returns ``False`` afterwards."""
        if self._closed:
            return
        try:
            if self._owes_hold and (self.ending is None or self.ending[0] is not Ending.SILENCE):
                self._final_hold()
        finally:
            self._closed = True
            self._stop.set()
            self._socket.close()

    # -- extras -----------------------------------------------------------------------

    def stop(self) -> None:
        """Make a (possibly blocked, other-thread) ``tick`` return ``False``; thread-safe."""
        self._stop.set()

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        return self._socket.getsockname()

    @property
    def peer(self) -> tuple[str, int] | None:
        """The controller's ``(host, port)``: given, or locked onto; ``None`` before the first valid measurement."""
        return self._peer

    @property
    def measurement(self) -> MeasurementDatagram | None:
        """The latest accepted measurement datagram (full FRI data: joints, Jacobian, KRL variables)."""
        return self._measurement

    @property
    def force_enabled(self) -> bool:
        """Whether the link has been healthy long enough to pass on force."""
        return self._force_enabled

    @property
    def commanding(self) -> bool:
        """Whether the answer to the latest measurement would carry the caller's wrench."""
        m = self._measurement
        return (
            m is not None
            and self._force_enabled
            and m.state == FriState.CMD
            and m.quality >= self.min_quality
            and m.power != 0
            and m.error == 0
            and m.control == FriControl.CART_IMPEDANCE
        )

    def __enter__(self) -> FRIBackend:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------

    def _receive_all(self) -> bool:
        """Read every queued datagram; keep the newest valid measurement. True if one was accepted."""
        candidate = None
        skipped = 0
        while True:
            try:
                data, source = self._socket.recvfrom(_RECEIVE_BUFFER)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on Linux; nothing to read
                break
            self.stats.received += 1
            if not self._from_controller(source):
                self.stats.foreign += 1
                continue
            try:
                measurement = MeasurementDatagram.decode(data)
            except MalformedDatagram as error:
                self.stats.malformed += 1
                reason = str(error)
                self.stats.malformed_reasons[reason] = self.stats.malformed_reasons.get(reason, 0) + 1
                continue
            if self._peer is None:
                self._peer = source
                logger.info("FRI: locked onto the controller at %s:%d", *source)
            reference = candidate.send_seq if candidate is not None else self._newest_seq
            if reference is not None:
                distance = sequence_distance(measurement.send_seq, reference)
                if distance == 0:
                    self.stats.duplicated += 1
                    continue
                if distance < 0:
                    self.stats.late += 1
                    self._late_since_accept += 1
                    continue
            if candidate is not None:
                skipped += 1
            candidate = measurement
        if candidate is None:
            return False
        self.stats.skipped += skipped
        self._accept(candidate, skipped)
        return True

    def _from_controller(self, source: tuple[str, int]) -> bool:
        """Whether a datagram from ``source`` may be the controller's."""
        if self._peer is not None:
            return tuple(source) == self._peer
        return self._peer_host is None or source[0] == self._peer_host

    def _reading(self, measurement: MeasurementDatagram) -> RobotReading:
        position, orientation = frame_to_pose(measurement.msr_cart_pos)
        return RobotReading(
            time=measurement.timestamp - self._first_timestamp,
            position=position,
            orientation=orientation,
            wrench=wrench_from_fri(measurement.est_ext_tcp_ft),
        )

    def _accept(self, measurement: MeasurementDatagram, skipped: int) -> None:
        """Make ``measurement`` the one to answer and update the link health."""
        gap = 0 if self._newest_seq is None else sequence_distance(measurement.send_seq, self._newest_seq) - 1
        self.stats.missed += gap - skipped
        self.stats.accepted += 1
        if self._first_timestamp is None:
            self._first_timestamp = measurement.timestamp
        self._measurement = measurement
        self._pending = True
        self._newest_seq = measurement.send_seq
        self._late_since_accept = 0
        self._last_accept_time = time.perf_counter()
        if gap >= self.max_misses:
            self._disable_force(f"{gap} consecutive measurements missed")
        # The measurement after a gap is the first of a new gap-free run.
        self._healthy_run = 1 if gap > 0 else self._healthy_run + 1
        if not self._force_enabled and self._healthy_run >= self.recovery_cycles:
            self._force_enabled = True
            logger.info("FRI link healthy for %d cycles: force enabled", self._healthy_run)
        if self.limits is not None:
            self._check_plausibility(measurement)

    def _check_plausibility(self, measurement: MeasurementDatagram) -> None:
        """Answer an implausible measurement at once with a hold at the last plausible frame; end the link."""
        reading = self._reading(measurement)
        previous = None if self._plausible is None else self._plausible[1]
        problem = self.limits.implausible(reading, previous, self.control_period)
        if problem is None:
            self._plausible = (measurement, reading)
            return
        self.stats.implausible += 1
        self._disable_force(problem)
        logger.error("FRI: %s; holding at the last plausible frame and ending the run", problem)
        if self._plausible is not None:
            self._answer(np.zeros(6), self._plausible[0].msr_cart_pos)
            self.stats.hold_commands += 1
        self._pending = False
        self.ending = (Ending.SAFETY, problem)

    def _final_hold(self) -> None:
        """Answer the next measurement with a hold, waiting at most ``max_misses + 1`` cycles and ``_FINAL_HOLD_WAIT``."""
        deadline = time.perf_counter() + min((self.max_misses + 1) * self.control_period, _FINAL_HOLD_WAIT)
        while not self._pending:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                logger.warning("FRI: no measurement came to answer with a final hold")
                return
            readable, _, _ = select.select([self._socket], [], [], remaining)
            if readable:
                self._receive_all()
            if not self._owes_hold:  # an implausible measurement was answered with a hold meanwhile
                return
        self._answer(np.zeros(6))
        self.stats.hold_commands += 1

    def _lose_link(self, reason: str) -> None:
        """Disable force; if only late datagrams came meanwhile, the controller restarted its counter: resync."""
        self._disable_force(reason)
        if self._late_since_accept and self._newest_seq is not None:
            self._resync(f"{reason}, {self._late_since_accept} older datagrams instead")

    def _disable_force(self, reason: str) -> None:
        """Hold from now on until ``recovery_cycles`` gap-free measurements have arrived."""
        if self._force_enabled:
            logger.warning("FRI link degraded (%s): holding position, force disabled", reason)
        if self._force_enabled or self._healthy_run > 0:
            self.stats.link_losses += 1
        self._force_enabled = False
        self._healthy_run = 0

    def _resync(self, reason: str) -> None:
        logger.info("FRI sequence tracking restarted: %s", reason)
        self.stats.resyncs += 1
        self._newest_seq = None
        self._late_since_accept = 0

    def _clamp(self, wrench: np.ndarray) -> np.ndarray:
        """Scale force and torque down (keeping direction) to ``max_force``/``max_torque``."""
        clamped = wrench.copy()
        for part, limit in ((slice(0, 3), self.max_force), (slice(3, 6), self.max_torque)):
            norm = float(np.linalg.norm(clamped[part]))
            if norm > limit:
                clamped[part] *= limit / norm
                self.stats.clamped += 1
        return clamped

    def _answer(self, wrench: np.ndarray, frame: np.ndarray | None = None) -> None:
        """Send the command for the pending measurement to the controller: ``frame`` (default the
        measured one, mirrored), ``wrench`` as addTcpFT."""
        self._pending = False
        self._owes_hold = bool(np.any(wrench != 0))
        self._sequence = (self._sequence + 1) % SEQUENCE_MODULUS
        command = CommandDatagram(
            send_seq=self._sequence,
            refl_seq=self._measurement.send_seq,
            krl_real=self.krl_real,
            krl_int=self.krl_int,
            krl_bool=self.krl_bool,
            cmd_flags=int(CARTESIAN_IMPEDANCE_FLAGS),
            cart_pos=self._measurement.msr_cart_pos if frame is None else frame,
            add_tcp_ft=wrench_to_fri(wrench),
            cart_stiffness=np.zeros(6),
            cart_damping=self.cart_damping,
        )
        try:
            self._socket.sendto(command.encode(), self._peer)
            self.stats.commands += 1
        except OSError as error:
            self.stats.send_errors += 1
            logger.warning("FRI command not sent: %s", error)
