"""The plant emulator core: n RRR fingers, their actuators, sensors and faults, and the held object.

Pure and deterministic: no I/O, no asyncio. One :meth:`Plant.step` advances one control tick
(``dt_s``, torques held), integrated with ``substeps`` semi-implicit (symplectic) Euler steps.
"""

from __future__ import annotations

import importlib
import math
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cangrip.hil_sim.plant.config import ContactParams, LinkParams, ObjectParams, PlantConfig
from cangrip.hil_sim.plant.contact import contact_forces, penetration
from cangrip.hil_sim.plant.dynamics import (
    FingerModel,
    rotation,
    tip_position,
)
from cangrip.hil_sim.plant.faults import FaultEvent, FaultKind, PlantEvent
from cangrip.hil_sim.plant.grasp import GraspStart, ring_grasp

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_T_OK, _T_STUCK, _T_FALSE, _T_LATE = 0, 1, 2, 3

KERNELS = ("c", "numba")
"""The plant's compiled kernels (``integrate`` and ``link_depths``), bit for bit the same results: ``c``
the extension built at install (:mod:`hil_sim.plant._ckernel`, hil_sim/plant/_ckernel.c), ``numba`` the
fallback (:mod:`hil_sim.plant._kernel`, :mod:`hil_sim.plant.collision`), compiled at the first run."""

_CKERNEL = "cangrip.hil_sim.plant._ckernel"
_kernel_fns: dict[str, tuple[Callable[..., None], Callable[..., None]]] = {}


def c_kernel_available() -> bool:
    """Whether the C kernel was built (``pip install`` with a C compiler, or tools/build_ckernel.py)."""
    try:
        importlib.import_module(_CKERNEL)
    except ImportError:
        return False
    return True


def choose_kernel(kernel: str | None = None) -> str:
    """The kernel a plant runs: ``kernel`` if given, else ``$CANGRIP_KERNEL`` if set, else ``auto``; ``auto``
    is ``c`` where the C kernel is built and ``numba`` otherwise. Asking for ``c`` where it is not built is
    an error (``auto`` falls back silently)."""
    src = "kernel"
    if kernel is None:
        kernel, src = os.environ.get("CANGRIP_KERNEL", "") or "auto", "$CANGRIP_KERNEL"
    if kernel not in (*KERNELS, "auto"):
        raise ValueError(f"Plant: {src} must be one of auto, c, numba, got {kernel!r}")
    if kernel == "numba":
        return kernel
    if c_kernel_available():
        return "c"
    if kernel == "c":
        raise ValueError(f"Plant: {src} is 'c' but the C kernel (cangrip.hil_sim.plant._ckernel) is not built: "
                         "reinstall with a C compiler, or run tools/build_ckernel.py in a checkout")
    return "numba"


def kernel_functions(kernel: str) -> tuple[Callable[..., None], Callable[..., None]]:
    """(integrate, link_depths) of ``kernel`` (``c`` or ``numba``); numba is imported only here, so a
    process on the C kernel never imports it."""
    fns = _kernel_fns.get(kernel)
    if fns is None:
        if kernel == "c":
            ck = importlib.import_module(_CKERNEL)
            fns = (ck.integrate, ck.link_depths)
        else:
            from cangrip.hil_sim.plant._kernel import integrate
            from cangrip.hil_sim.plant.collision import link_depths

            fns = (integrate, link_depths)
        _kernel_fns[kernel] = fns
    return fns


@dataclass(frozen=True)
class SensorReading:
    """What one finger's sensors report for one tick (the finger's sensor frame)."""

    tick: int
    angles_rad: Array
    """(3,) encoder angles: quantised, noisy, maybe NaN, rad."""
    blocked: tuple[bool, bool, bool]
    """Blocked-joint transducer outputs."""
    tip_force_N: Array
    """(2,) force the tip exerts on the object, finger frame, quantised and noisy, N."""


@dataclass(frozen=True)
class PlantState:
    """A snapshot of the true state (copies), SI units; world frame unless said otherwise."""

    tick: int
    time_s: float
    q_rad: Array
    """(n, 3) joint angles."""
    qd_radps: Array
    """(n, 3) joint speeds."""
    torque_Nm: Array
    """(n, 3) actuator output torques (after saturation and lag)."""
    seized: BoolArray
    """(n, 3) joints currently seized."""
    stuck: BoolArray
    """(n, 3) joints held by static friction or by their seizure at this instant."""
    tip_w_m: Array
    """(n, 2) fingertip positions."""
    object_pose: Array
    """(3,) x m, y m, theta rad (counter-clockwise); zeros when there is no object."""
    object_vel: Array
    """(3,) vx m/s, vy m/s, omega rad/s."""
    contact: BoolArray
    """(n,) tip in contact."""
    slipping: BoolArray
    """(n,) contact slipped during the last tick."""
    force_on_object_w_N: Array
    """(n, 2) force each tip exerts on the object (world)."""
    force_on_object_f_N: Array
    """(n, 2) the same in each finger's frame (the paper's F)."""
    normal_force_N: Array
    """(n,) contact normal forces."""
    tangential_force_N: Array
    """(n,) magnitude of the contact friction forces."""
    dropped: bool


class Plant:
    """The plant: ``Plant(config, seed)``, then :meth:`step` once per control tick.

    :param config: all parameters (:class:`PlantConfig`).
    :param seed: seeds the sensor noise; the same seed and inputs give bit-identical outputs.
    :param grasp: initial joint angles and actuator torques (e.g. from :func:`ring_grasp`); its bases
        must be the config's. Without it the fingers start at ``q0`` (default zeros) with zero torque.
    :param object_pose: initial (x, y, theta) of the object, m and rad.

    :param kernel: ``c``, ``numba`` or ``auto`` (:func:`choose_kernel`; default ``$CANGRIP_KERNEL``, else
        ``auto``): which compiled kernel runs the substeps and the link collisions (:data:`KERNELS`; both
        give the same bits). :attr:`kernel` says which one this plant runs.

    The substeps run in a compiled loop: the C extension :mod:`hil_sim.plant._ckernel` built at install,
    or where it is not built :mod:`hil_sim.plant._kernel` (numba, a dependency); the same algorithm on the
    pure functions of :mod:`hil_sim.plant.dynamics` is the tests' oracle (tests/oracles/plant_numpy.py).
    """

    def __init__(
        self,
        config: PlantConfig,
        seed: int = 0,
        grasp: GraspStart | None = None,
        q0: Array | None = None,
        object_pose: Sequence[float] = (0.0, 0.0, 0.0),
        kernel: str | None = None,
    ) -> None:
        self.config = config
        self.kernel = choose_kernel(kernel)
        """The compiled kernel this plant runs: ``c`` or ``numba`` (:data:`KERNELS`)."""
        n = config.n_fingers
        self.n = n
        self._model = FingerModel.from_params(config.links)
        self._l = config.links.link_length_m
        self._rng = np.random.default_rng(seed)
        self._h = config.dt_s / config.substeps
        tc = config.actuator.time_constant_s
        self._lag = 1.0 if tc <= 0.0 else -math.expm1(-self._h / tc)
        self._base_pos = np.array([[b.x_m, b.y_m] for b in config.bases])
        self._base_R = rotation(np.array([b.angle_rad for b in config.bases]))  # (n, 2, 2)
        self._base_RT = np.ascontiguousarray(np.swapaxes(self._base_R, 1, 2))
        self._rigid = config.links.model == "rigid"
        self._diag_M = np.diag(config.links.diag_inertia_kgm2)
        self._diag_C = np.array(config.links.diag_damping_Nms)
        self._viscous = config.links.viscous_Nms if self._rigid else 0.0
        g = config.gravity_mps2
        self._g_w: Array | None = None
        self._g_f: Array | None = None
        if g is not None:
            self._g_w = np.array(g, dtype=float)
            self._g_f = np.einsum("nji,j->ni", self._base_R, self._g_w)
        self._g_f_arr = np.zeros((n, 2)) if self._g_f is None else np.ascontiguousarray(self._g_f)
        self._g_w_arr = np.zeros(2) if self._g_w is None else self._g_w

        self.q = np.zeros((n, 3))
        self.qd = np.zeros((n, 3))
        self.tau_act = np.zeros((n, 3))
        self.tau_cmd = np.zeros((n, 3))
        if grasp is not None:
            gb = np.array([[b.x_m, b.y_m, b.angle_rad] for b in grasp.bases])
            cb = np.array([[b.x_m, b.y_m, b.angle_rad] for b in config.bases])
            if gb.shape != cb.shape or not np.allclose(gb, cb, rtol=0.0, atol=1e-12):
                raise ValueError(
                    "Plant: grasp.bases differ from config.bases (build both from the same grasp)"
                )
            self.q[:] = grasp.q0
            self.tau_act[:] = grasp.holding_torques
            self.tau_cmd[:] = grasp.holding_torques
        elif q0 is not None:
            self.q[:] = self._check_array("q0", q0, (n, 3))
        self.seized = np.zeros((n, 3), dtype=bool)
        self._tau_lim = np.full((n, 3), config.actuator.torque_limit_Nm)
        self.stuck = np.zeros((n, 3), dtype=bool)
        self._break_dir = np.zeros((n, 3))

        self.obj_pose = np.array(object_pose, dtype=float)
        if self.obj_pose.shape != (3,) or not np.all(np.isfinite(self.obj_pose)):
            raise ValueError(
                f"Plant: object_pose must be 3 finite numbers (x m, y m, theta rad), got {object_pose!r}"
            )
        self.obj_vel = np.zeros(3)
        self._anchor_b = np.zeros((n, 2))
        self._active = np.zeros(n, dtype=bool)
        self._f_on_finger = np.zeros((n, 2))
        self._fn = np.zeros(n)
        self._ft = np.zeros(n)
        self._slipped = np.zeros(n, dtype=bool)
        if config.obj is not None:
            self._init_contacts()

        # transducers and encoder faults
        self._tmode = np.zeros((n, 3), dtype=np.int8)
        self._tdelay = np.zeros((n, 3), dtype=np.int64)
        self._seize_changes: list[list[list[tuple[int, bool]]]] = [
            [[(0, False)] for _ in range(3)] for _ in range(n)
        ]
        self._burst_until = np.full((n, 3), -1, dtype=np.int64)
        self._burst_std = np.zeros((n, 3))
        self._nan_until = np.full((n, 3), -1, dtype=np.int64)
        self._spike = np.zeros((n, 3))

        self.tick = 0
        self.events: list[PlantEvent] = []
        self._schedule: list[FaultEvent] = []
        self._no_contact_ticks = 0
        self._dropped = False
        self.object_fixed = False
        """The rig's fixture holds the object (``fix_object``): it neither moves nor falls; the contacts
        still press on it and the fingers feel their forces."""
        self._prev_active = self._active.copy()
        self._prev_slip = np.zeros(n, dtype=bool)
        self._prev_moving_seized = np.zeros((n, 3), dtype=bool)
        self._readings: list[SensorReading] = []
        # link collisions (hil_sim.plant.collision): episodes, and the ones going on by (finger, link, with)
        self.collisions: list[dict[str, Any]] = []
        """One entry per collision episode: ``tick`` (first tick), ``t_s``, ``finger`` and ``link`` (1-based),
        ``other`` ("object" or "finger J": what it penetrates), ``depth_m`` (deepest), ``ticks`` (its length)."""
        self._coll_open: dict[tuple[int, int, int], dict[str, Any]] = {}
        self._coll_out = np.full((n, 3, n + 1), -math.inf)
        self._coll_pts = np.zeros((n, 4, 2))
        self._sample_sensors()

    # ------------------------------------------------------------------ public API

    @classmethod
    def with_ring_grasp(
        cls,
        n_fingers: int = 3,
        squeeze_N: float = 2.0,
        seed: int = 0,
        **config_fields: Any,
    ) -> tuple[Plant, GraspStart]:
        """A plant holding its disc (``config_fields['obj']`` or the default) with n fingers equally
        spaced around it, each pressing ``squeeze_N``; the actuators start at the holding torques.
        Other ``config_fields`` go to :class:`PlantConfig` (not ``bases``: they come from the grasp)."""
        obj = config_fields.get("obj", ObjectParams())
        if obj is None or obj.shape != "circle":
            raise ValueError("Plant.with_ring_grasp: needs a circular object (config field 'obj')")
        links = config_fields.get("links", LinkParams())
        contact = config_fields.get("contact", ContactParams())
        g = ring_grasp(
            n_fingers,
            obj.size_m[0],
            squeeze_N,
            links,
            contact.normal_stiffness_Npm,
            gravity_mps2=config_fields.get("gravity_mps2"),
        )
        cfg = PlantConfig(bases=g.bases, **config_fields)
        return cls(cfg, seed=seed, grasp=g), g

    def schedule(self, events: Iterable[FaultEvent]) -> None:
        """Queue faults; each takes effect at the start of its tick (see :class:`FaultEvent`)."""
        for ev in events:
            ev.validate(self.n)
            self._schedule.append(ev)
        self._schedule.sort()

    def apply_fault(self, event: FaultEvent) -> None:
        """Apply a fault now (it is logged at the current tick, whatever ``event.tick`` says)."""
        event.validate(self.n)
        self._apply(event)

    def fix_object(self, fixed: bool) -> None:
        """Clamp the object in the rig's fixture at its current pose (True: it stays there, at rest,
        whatever the contacts and gravity do: an infinitely stiff mount), or release it (False: it
        starts at rest from where the fixture held it)."""
        self.object_fixed = bool(fixed)
        self.obj_vel[:] = 0.0

    def step(self, torques: Sequence[Array]) -> None:
        """Advance one control tick with the commanded torques (one (3,) array per finger, N*m).

        The commands are saturated at the torque limit and filtered by the actuator lag. A finger whose
        command holds NaN/Inf keeps its previous command (logged as "nonfinite_command").
        """
        if len(torques) != self.n:
            raise ValueError(f"Plant.step: got torques for {len(torques)} fingers, expected {self.n}")
        lim = self._tau_lim
        try:
            a = np.asarray(torques, dtype=float)
        except ValueError:  # ragged: the loop below names the bad finger
            a = np.empty(0)
        if a.shape == (self.n, 3) and np.isfinite(a).all():
            np.minimum(np.maximum(a, -lim), lim, out=self.tau_cmd)
        else:
            for i, t in enumerate(torques):
                ai = np.asarray(t, dtype=float)
                if ai.shape != (3,):
                    raise ValueError(f"Plant.step: torques[{i}] has shape {ai.shape}, expected (3,)")
                if not np.all(np.isfinite(ai)):
                    self.events.append(PlantEvent(self.tick, "nonfinite_command", i, -1, repr(ai.tolist())))
                    continue
                self.tau_cmd[i] = np.minimum(np.maximum(ai, -lim[i]), lim[i])
        while self._schedule and self._schedule[0].tick <= self.tick:
            self._apply(self._schedule.pop(0))
        self._slipped[:] = False
        self._integrate()
        self.tick += 1
        self._tick_events()
        if self.config.collision.enabled:
            self._check_collisions()
        self._sample_sensors()

    def sensors(self, finger: int) -> SensorReading:
        """The sensor reading of ``finger`` for the current tick (sampled once per tick)."""
        if not (0 <= finger < self.n):
            raise ValueError(f"Plant.sensors: finger must be in 0..{self.n - 1}, got {finger!r}")
        return self._readings[finger]

    @property
    def state(self) -> PlantState:
        """A copy of the true state."""
        f_obj_w = -self._f_on_finger
        f_obj_f = np.einsum("nji,nj->ni", self._base_R, f_obj_w)
        return PlantState(
            tick=self.tick,
            time_s=self.tick * self.config.dt_s,
            q_rad=self.q.copy(),
            qd_radps=self.qd.copy(),
            torque_Nm=self.tau_act.copy(),
            seized=self.seized.copy(),
            stuck=self.stuck.copy(),
            tip_w_m=self.tips_world(),
            object_pose=self.obj_pose.copy(),
            object_vel=self.obj_vel.copy(),
            contact=self._active.copy(),
            slipping=self._slipped.copy(),
            force_on_object_w_N=f_obj_w,
            force_on_object_f_N=f_obj_f,
            normal_force_N=self._fn.copy(),
            tangential_force_N=self._ft.copy(),
            dropped=self._dropped,
        )

    def tips_world(self) -> Array:
        """(n, 2) true fingertip positions in the world, m."""
        tip_f = tip_position(self.q, self._l)
        return np.asarray(self._base_pos + np.einsum("nij,nj->ni", self._base_R, tip_f))

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _check_array(name: str, value: Array, shape: tuple[int, ...]) -> Array:
        a = np.asarray(value, dtype=float)
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise ValueError(f"Plant: {name} must be finite with shape {shape}, got shape {a.shape}")
        return a

    def _init_contacts(self) -> None:
        assert self.config.obj is not None
        tip_w = self.tips_world()
        depth, _ = penetration(tip_w, self.obj_pose[:2], float(self.obj_pose[2]), self.config.obj)
        self._active = depth > 0.0
        c, s = math.cos(self.obj_pose[2]), math.sin(self.obj_pose[2])
        d = tip_w - self.obj_pose[:2]
        self._anchor_b = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
        # start in equilibrium: the contact forces of the initial penetration
        self._contact(tip_w, np.zeros((self.n, 2)))

    def _contact(self, tip_w: Array, tipvel_w: Array) -> None:
        """Contact forces for the current state; updates anchors, activity, forces."""
        obj = self.config.obj
        assert obj is not None
        pos, th = self.obj_pose[:2], float(self.obj_pose[2])
        depth, nrm = penetration(tip_w, pos, th, obj)
        c, s = math.cos(th), math.sin(th)
        ab = self._anchor_b
        anchor_w = pos + np.stack([c * ab[:, 0] - s * ab[:, 1], s * ab[:, 0] + c * ab[:, 1]], -1)
        r = tip_w - pos
        w = self.obj_vel[2]
        vmat = self.obj_vel[:2] + w * np.stack([-r[:, 1], r[:, 0]], -1)
        cf = contact_forces(depth, nrm, tip_w, tipvel_w - vmat, anchor_w, self._active, self.config.contact)
        d = cf.anchor_w - pos
        self._anchor_b = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
        self._active = cf.active
        self._slipped |= cf.slipping
        self._f_on_finger = cf.on_finger_N
        self._fn = cf.normal_N
        self._ft = np.sqrt((cf.tangential_N**2).sum(-1))

    def _integrate(self) -> None:
        """The tick's ``substeps`` steps of the state arrays, in place (the kernel is loaded at the first
        tick, numba's imported if it is numba: a process that only builds plants does not pay it)."""
        integrate = kernel_functions(self.kernel)[0]
        cfg = self.config
        obj = cfg.obj
        fixed = self.object_fixed
        size = np.zeros(2)
        if obj is not None:
            size[: len(obj.size_m)] = obj.size_m
        c = cfg.contact
        integrate(
            cfg.substeps, self._h, self._lag, self._l,
            self.q, self.qd, self.tau_act, self.tau_cmd, self.seized, self.stuck, self._break_dir,
            self._base_pos, self._base_R, self._model.h, self._model.rotor, self._model.gcoef,
            self._rigid, np.ascontiguousarray(np.diag(self._diag_M)), self._diag_C, self._viscous,
            self._g_f is not None, self._g_f_arr, np.zeros(2) if fixed else self._g_w_arr,
            cfg.links.coulomb_Nm, cfg.seize.slip_Nm, cfg.seize.breakaway_Nm,
            obj is not None, 0 if obj is None or obj.shape == "circle" else 1, size,
            # the fixture: an infinite mass that gravity does not move (the kernel then adds nothing)
            math.inf if fixed else (1.0 if obj is None else obj.mass_kg),
            math.inf if fixed else (1.0 if obj is None else obj.inertia),
            self.obj_pose, self.obj_vel, self._anchor_b, self._active, self._slipped,
            self._f_on_finger, self._fn, self._ft,
            c.normal_stiffness_Npm, c.normal_damping_Nspm, c.tangential_stiffness_Npm,
            c.tangential_damping_Nspm, c.friction_coefficient,
        )  # fmt: skip

    def _apply(self, ev: FaultEvent) -> None:
        i, j, k = ev.finger, ev.joint, ev.kind
        dt = self.config.dt_s
        if k is FaultKind.SEIZE:
            self.seized[i, j] = True
            self.stuck[i, j] = True
            self.qd[i, j] = 0.0
            self._seize_changes[i][j].append((self.tick, True))
        elif k is FaultKind.RELEASE:
            self.seized[i, j] = False
            self._seize_changes[i][j].append((self.tick, False))
        elif k is FaultKind.TRANSDUCER_STUCK:
            self._tmode[i, j] = _T_STUCK
        elif k is FaultKind.TRANSDUCER_FALSE_ALARM:
            self._tmode[i, j] = _T_FALSE
        elif k is FaultKind.TRANSDUCER_LATE:
            self._tmode[i, j] = _T_LATE
            self._tdelay[i, j] = round(ev.delay_s / dt)
        elif k is FaultKind.TRANSDUCER_OK:
            self._tmode[i, j] = _T_OK
        elif k is FaultKind.ENCODER_NOISE_BURST:
            self._burst_until[i, j] = self.tick + max(1, round(ev.duration_s / dt))
            self._burst_std[i, j] = abs(ev.magnitude)
        elif k is FaultKind.ENCODER_SPIKE:
            self._spike[i, j] = ev.magnitude
        elif k is FaultKind.ENCODER_NAN:
            self._nan_until[i, j] = self.tick + max(1, round(ev.duration_s / dt))
        elif k is FaultKind.TORQUE_LIMIT:
            self._tau_lim[i, j] = min(abs(ev.magnitude), self.config.actuator.torque_limit_Nm)
        elif k is FaultKind.CLEAR:
            if self.seized[i, j]:
                self.seized[i, j] = False
                self._seize_changes[i][j].append((self.tick, False))
            self._tmode[i, j] = _T_OK
            self._burst_until[i, j] = -1
            self._nan_until[i, j] = -1
            self._spike[i, j] = 0.0
            self._tau_lim[i, j] = self.config.actuator.torque_limit_Nm
        detail = f"magnitude={ev.magnitude} duration_s={ev.duration_s} delay_s={ev.delay_s}"
        self.events.append(PlantEvent(self.tick, k.value, i, j, detail))

    def _tick_events(self) -> None:
        t = self.tick
        ev = self.events
        if self.config.obj is not None:
            if not np.array_equal(self._active, self._prev_active):
                for i in np.flatnonzero(self._active != self._prev_active):
                    ev.append(PlantEvent(t, "contact_made" if self._active[i] else "contact_lost", int(i)))
                self._prev_active = self._active.copy()
            if not np.array_equal(self._slipped, self._prev_slip):
                for i in np.flatnonzero(self._slipped != self._prev_slip):
                    ev.append(PlantEvent(t, "slip_start" if self._slipped[i] else "slip_end", int(i)))
                self._prev_slip = self._slipped.copy()
            if self._active.any() or self.object_fixed:  # a clamped object is held, not dropped
                self._no_contact_ticks = 0
                if self._dropped:
                    self._dropped = False
                    ev.append(PlantEvent(t, "regrasped"))
            else:
                self._no_contact_ticks += 1
                if not self._dropped and self._no_contact_ticks * self.config.dt_s > self.config.drop_after_s:
                    self._dropped = True
                    ev.append(
                        PlantEvent(t, "dropped", detail=f"no contact for {self._no_contact_ticks} ticks")
                    )
        moving = self.seized & ~self.stuck
        if not np.array_equal(moving, self._prev_moving_seized):
            for i, j in zip(*np.nonzero(moving != self._prev_moving_seized), strict=True):
                kind = "joint_breakaway" if moving[i, j] else "joint_restick"
                ev.append(PlantEvent(t, kind, int(i), int(j)))
            self._prev_moving_seized = moving

    def link_depths(self) -> Array:
        """(n, 3, n + 1) penetration depths of every link now, m (``hil_sim.plant.collision``): column 0
        the object, column 1 + j finger j's links (-inf: not applicable)."""
        link_depths = kernel_functions(self.kernel)[1]
        obj = self.config.obj
        disc = obj is not None and obj.shape == "circle"
        link_depths(self.q, self._base_pos, self._base_R, self._l, disc, float(self.obj_pose[0]),
                    float(self.obj_pose[1]), obj.size_m[0] if disc and obj is not None else 0.0,
                    self.config.collision.link_radius_m, self._coll_pts, self._coll_out)
        return self._coll_out

    def _check_collisions(self) -> None:
        """Open, extend and close the collision episodes of this tick; a PlantEvent "collision" per new one."""
        d = self.link_depths()
        tol = self.config.collision.tol_m
        if not self._coll_open and not d.max() > tol:  # the usual tick: nothing touches, nothing to close
            return
        hits = np.argwhere(d > tol)
        t = self.tick
        seen = set()
        for i, k, w in hits.tolist():
            key = (i, k, w)
            seen.add(key)
            depth = float(d[i, k, w])
            ep = self._coll_open.get(key)
            if ep is None:
                what = "object" if w == 0 else f"finger {w}"
                ep = {"tick": t, "t_s": t * self.config.dt_s, "finger": i + 1, "link": k + 1, "other": what,
                      "depth_m": depth, "ticks": 1}
                self._coll_open[key] = ep
                self.collisions.append(ep)
                self.events.append(PlantEvent(t, "collision", i, k, f"link {k + 1} with {what}, depth {depth:.3e} m"))
            else:
                ep["ticks"] += 1
                ep["depth_m"] = max(ep["depth_m"], depth)
        for key in [kk for kk in self._coll_open if kk not in seen]:
            del self._coll_open[key]

    def _transducer(self, i: int, j: int) -> bool:
        mode = self._tmode[i, j]
        if mode == _T_STUCK:
            return False
        if mode == _T_FALSE:
            return True
        if mode == _T_LATE:
            when = self.tick - 1 - int(self._tdelay[i, j])  # reading t shows the state of step t-1
            state = False
            for tk, s in self._seize_changes[i][j]:
                if tk <= when:
                    state = s
            return state
        return bool(self.seized[i, j])

    def _sample_sensors(self) -> None:
        n = self.n
        enc = self.config.encoder
        fs = self.config.force_sensor
        z = self._rng.standard_normal((n, 8))  # encoder noise (3), burst noise (3), force noise (2)
        t = self.tick
        raw = self.q + enc.noise_std_rad * z[:, 0:3] + self._spike
        if self._burst_until.max() >= t:
            raw += np.where(self._burst_until >= t, self._burst_std, 0.0) * z[:, 3:6]
        if self._spike.any():
            self._spike[:] = 0.0
        lsb = enc.lsb_rad
        ang = np.rint(raw / lsb) * lsb
        if self._nan_until.max() >= t:
            ang[self._nan_until >= t] = np.nan
        f_obj_f = -np.matmul(self._base_RT, self._f_on_finger[:, :, None])[:, :, 0]
        f = f_obj_f + fs.noise_std_N * z[:, 6:8]
        f = np.minimum(np.maximum(np.rint(f / fs.resolution_N) * fs.resolution_N, -fs.range_N), fs.range_N)
        if self._tmode.any():
            blocked = [
                (self._transducer(i, 0), self._transducer(i, 1), self._transducer(i, 2)) for i in range(n)
            ]
        else:
            blocked = [(a, b, c) for a, b, c in self.seized.tolist()]
        self._readings = [SensorReading(t, ang[i], blocked[i], f[i]) for i in range(n)]
