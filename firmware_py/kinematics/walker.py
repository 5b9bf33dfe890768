"""The paper's IK bookkeeping (STEPs 2-35): a stateful walker over a trajectory of tip targets (SI)."""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from .geometry import Point, Vec, fk
from .obstacles import Obstacles
from .solver import IKResult, solve

#: the paper's messages for the statuses (STEP 6, 31, 36)
MESSAGES = {
    "ok": "positioned",
    "unreachable_workspace": "point outside the workspace (STEP 6)",
    "impossible_blocking": "impossible action because of blocking (STEP 31)",
    "joint_limits": "impossible displacement (STEP 36)",
}


@dataclass(frozen=True, slots=True)
class WalkStep:
    """One target of the walk and its outcome.

    Attributes:
        k: the paper's step index the target was tried at (it advances only on success, D11).
        target: the tip target (m).
        blocked: the blocking status passed in for this target.
        result: the IK result (for a failure, ``result.q`` is the nearest configuration, not executed).
        advanced: True when θ_k was accepted and k moved on.
        message: the paper's message, with the joints on a stop for STEP 36.
    """

    k: int
    target: Point
    blocked: tuple[bool, bool, bool]
    result: IKResult
    advanced: bool
    message: str


@dataclass
class IKWalker:
    """Stateful IK over a trajectory: θ, M1, M2, M3 start from θ0 (D10); k advances only on success (D11).

    Attributes:
        l: link length (m).
        q: the current θ_{k-1} (rad).
        limits: joint stops, as for :func:`solve`.
        tol: length tolerance relative to l.
        tie_break: "paper" or "min_displacement".
        min_conditioning: ``solve``'s guard against a two-joint pattern near its singularity (0: the paper's
            order as it is).
        k: the paper's step index (starts at 1, STEP 2).
        m1, m2, m3: joint points of ``q`` (m), kept from FK, never assumed equal to the target.
        history: every step tried, in order.
    """

    l: float
    q: tuple[float, float, float]
    limits: Sequence[Sequence[float | None] | None] | None = None
    tol: float = 1e-9
    tie_break: str = "paper"
    min_conditioning: float = 0.0
    k: int = 1
    m1: Point = (0.0, 0.0)
    m2: Point = (0.0, 0.0)
    m3: Point = (0.0, 0.0)
    history: list[WalkStep] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.q = (float(self.q[0]), float(self.q[1]), float(self.q[2]))
        self.m1, self.m2, self.m3 = fk(self.q, self.l)

    def step(
        self,
        target: Vec,
        blocked: Sequence[bool] = (False, False, False),
        phi: float | None = None,
        obstacles: Obstacles | None = None,
    ) -> WalkStep:
        """Try one target with this step's blocking status (STEP 3-35) and, optionally, the obstacles
        (discs, capsules) its links should keep clear of (``solve(obstacles=)``); returns the recorded step."""
        res = solve(
            self.q,
            self.l,
            target,
            limits=self.limits,
            blocked=blocked,
            phi=phi,
            tol=self.tol,
            tie_break=self.tie_break,
            obstacles=obstacles,
            min_conditioning=self.min_conditioning,
        )
        msg = MESSAGES[res.status]
        if res.status == "joint_limits":
            on = [f"L{j + 1}" for j in range(3) if res.on_stop[j] and res.dq[j] != 0.0]
            msg += f" for {', '.join(on) if on else 'the free joints'}"
        st = WalkStep(
            k=self.k,
            target=(float(target[0]), float(target[1])),
            blocked=(bool(blocked[0]), bool(blocked[1]), bool(blocked[2])),
            result=res,
            advanced=res.ok,
            message=msg,
        )
        if res.ok:  # STEP 33-35: θ_k and the joint points become the k-1 data
            self.q = res.q
            self.m1, self.m2, self.m3 = res.m1, res.m2, res.tip
            self.k += 1
        self.history.append(st)
        return st

    def run(self, targets: Iterable[Vec], blocked: Iterable[Sequence[bool]] | None = None) -> list[WalkStep]:
        """Walk a trajectory; ``blocked`` gives each target's blocking status (default: none blocked)."""
        out = []
        bl = iter(blocked) if blocked is not None else None
        for t in targets:
            out.append(self.step(t, next(bl) if bl is not None else (False, False, False)))
        return out
