"""Settings of the refinement NLP. Every field has its unit; defaults are what the benchmark
(benchmarks/bench_refine.py) runs. A hand can depart from them where its own benchmark says so
(:data:`HAND_DEFAULTS`, :meth:`RefineConfig.for_hand`): the refinement's entry points use the
hand's defaults when given no config."""

from __future__ import annotations

import dataclasses

from optigrasp.errors import InvalidConfig

__all__ = ["RefineConfig", "HAND_DEFAULTS"]

# Per hand, the fields whose default differs from RefineConfig's, each measured on that hand's
# benchmark (benchmarks/bench_refine.py --dataset assets/datasets/leap --max-grasps 120
# --perturbation-seed 2026,7: 240 seeds on its training objects). LEAP keeps IPOPT's own
# stopping rule, an unscaled objective and two repair linearizations: judged success 48.8 %
# against 42.9 % with the general defaults (45.4 % with repair_max_outer 2 alone), status ok
# 98.8 % against 97.1 %, for 18 % more IPOPT iterations per grasp (76.7 against 64.9). A hand
# not listed takes the general defaults. Shadow: LEAP's departures gave 39.8 % against 38.4 %
# judged success (528 seeds of assets/benchmarks/shadow_validation_grasps; within the noise) for
# 44 % more IPOPT iterations; a 3x stronger opposition term (lambda_opposition 30: the fingers'
# touch directions balance) gave 48.3 % against 38.4 % on the 528 seeds (48.9 % against 38.6 % on
# the 352 of perturbation seeds 7 and 11, 99.1 % within 1 mm against 98.9 %; 69 IPOPT iterations
# against 60); lambda_opposition 100 gave 51.4 % there but 96.0 % within 1 mm. On Allegro's
# benchmark (176 seeds, perturbation seed 2026) lambda_opposition 30 gave 60.2 % as the default
# did (98.9 % within 1 mm against 100 %), so it is Shadow's alone. LEAP's first solves
# also run to convergence (ipopt_first_max_iter 0): stopped after 8 iterations, judged success
# fell to 42.1 % from 46.7 % (34 grasps gained, 45 lost) for a 13 % lower median time (the
# same 240 seeds in one run, on a CPU where the other figures above read 46.7 %, not 48.8 %).
# Shadow takes no retry (retry_oppositions ()): its main weight is already the retry's first,
# and a retry at 100 was not measured on it.
HAND_DEFAULTS: dict[str, dict] = {
    "leap": {"repair_max_outer": 2, "ipopt_acceptable_iter": 0, "ipopt_obj_scaling": 1.0, "ipopt_first_max_iter": 0},
    "shadow": {"lambda_opposition": 30.0, "retry_oppositions": ()},
}


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Terms, constraints and solver settings of the refinement.

    Seed's terms (DVGG): ``lambda_ce`` × contact energy (Σ over contact candidates of their
    distance above ``contact_threshold_m``, m); ``lambda_d`` × proximity to the prior
    (‖δt‖²/σ_t² + ‖δω‖²/σ_ω² + ‖θ − θ₀‖²/σ_θ², with σ in ``proximity_scale_m`` and
    ``proximity_scale_rad``); penetration as hard constraints (signed distance ≥ −``epsilon_m``).

    Added: ``lambda_touch`` × Σ over fingers of ((d_f − ``touch_gap_m``) / ``touch_scale_m``)²,
    d_f the distance
    of the finger's contact candidate nearest the object — on any of its links
    (``touch_links="finger"``) or on its fingertip and distal links only (``"pad"``): every
    finger comes to ``touch_gap_m`` of the surface (the judge's squeeze closes the gap; fingers
    already pressing at the grasp posture push a free object away while the hand closes).
    ``lambda_opposition`` × ‖Σ_f u_f‖², u_f the unit direction from the object's centre to the
    finger's touch point: unit normal forces (normals taken radially) balance.

    Constraints: penetration planes linearized at every outer iteration, for the object pieces
    within ``activation_m`` of a geom, at its key points (≤ ``max_key_points`` of them); per link the
    ``penetration_slots_per_body`` most critical (key point, plane) rows enter the NLP, kept
    ``solver_margin_m`` inside the limit, each with an elastic slack priced at ``lambda_slack``
    per metre; a row whose point already has a plane in the link's slots with a normal within
    ``plane_dedup_cos`` (cosine) of its own is left out (many small pieces, one surface);
    self-collision between the ``self_slots`` closest non-adjacent link pairs within
    ``activation_m``, ≥ −``self_epsilon_m``, kept ``solver_margin_m`` inside it too.

    Outer loop: at most ``max_outer`` linearizations, continued up to ``max_outer_recovery``
    while the exact check still finds the hand in the object or in itself; trust region
    ``trust_translation_m``, ``trust_rotation_rad``, ``trust_joint_rad`` per iteration; stop
    when the step is below ``step_tolerance`` (max-norm, m and rad). IPOPT: ``ipopt_tol``,
    ``ipopt_constr_viol_tol``, ``ipopt_max_iter``, ``ipopt_mu_init`` (used by the ``"monotone"``
    strategy only: under the default ``"adaptive"`` one the benchmark's iteration counts are
    the same for 1e-3, 1e-2 and 1e-1), ``ipopt_mu_strategy``;
    ``ipopt_acceptable_tol`` with ``ipopt_acceptable_iter``: IPOPT stops once that many
    iterates in a row are within the acceptable tolerance (and within ``ipopt_constr_viol_tol``
    of the constraints, as a solved one; 0 turns it off); ``ipopt_obj_scaling``: IPOPT's
    ``obj_scaling_factor`` (the objective is of order 10–100 at the start);
    ``ipopt_first_max_iter`` (0: off): the iteration limit of the first solve of an outer loop
    that has more linearizations to come (``max_outer`` > 1): its result only sets the next
    linearization point, so IPOPT stops there early, and the outer loop does not stop on a small
    step of such a solve. ``ipopt_warm_start``: start each
    solve after the first from the previous linearization's multipliers (IPOPT's
    ``warm_start_init_point``; off, IPOPT computes its own: 2 % fewer iterations per grasp
    on the benchmark, but 62.7 % judged success against 64.0 %, 528 seeds, measured with
    ``repair_max_outer`` 2 and IPOPT's own stopping rule). The first solve of a grasp (and of
    its repair) has no multipliers to start from and always starts from IPOPT's own initial
    point. ``ipopt_extra``: further (option, value)
    pairs.
    ``jit``: compile the problem's functions with the system C compiler (about 25 s once per hand
    and configuration, then cached; about 15 % less time per grasp, bitwise the same iterates):
    ``"auto"`` (default) compiles when a compiler is found and the environment variable
    ``OPTIGRASP_JIT`` is not ``0``, else evaluates the functions interpreted; ``True`` compiles
    or raises CompilerUnavailable; ``False`` never compiles.

    Pregrasp: the first of ``pregrasp_tries`` (joint opening toward the open posture, rad;
    wrist back-off along −palm normal, m) from which the way to the grasp is free of the object
    (checked at the pregrasp and ``pregrasp_path_checks`` configurations between it and the
    grasp, interpolated as the judge does), else the one whose way penetrates least. Small
    openings come first: fingers that travel far during the approach still lag behind their
    targets (k_p = 5) when the squeeze begins and strike the object.

    Squeeze (``squeeze``): each finger's closing joints close until the finger touches the
    object (within ``squeeze_touch_m``; searched up to ``squeeze_search_rad`` by regula falsi
    on the finger's distance, safeguarded so that the bracket shrinks at least as fast as by
    ``squeeze_search_steps`` bisections, see ``Refiner.closures_to_contact``); then
    ``"balanced"``: joints offset by τ / ``squeeze_kp`` (the protocol's actuator gain), τ the
    torques of contact forces that balance on the object — each finger pushing ``squeeze_force_n`` along its normals plus
    whatever of its friction cone (μ ``squeeze_friction``, ``squeeze_cone_edges`` edges) balance
    needs, contacts being the hand bodies within ``squeeze_contact_gap_m``, least squares
    regularized by ``squeeze_regularization`` (N of net wrench traded for 1 N of added force:
    a balance bought with large internal forces makes fingers slam, see
    ``optigrasp.solvers.squeeze``); or
    ``"delta"``: closed by the hand's squeeze delta beyond contact.

    Synchronized contact (balanced squeeze): with ``squeeze_sync_ratio`` β > 0 the returned grasp
    is θ_contact − β (θ_squeeze − θ_contact) when that posture is free of the object, so that
    on the judge's linear ramp from grasp to squeeze every touching finger meets the object at
    the same moment (β / (1 + β) of the way) and the grip forces grow in proportion.

    Clearance: ``grasp_clearance_m`` — the solver keeps the grasp itself this far from the
    object (the squeeze makes the contact), so that reaching the grasp does not push it.

    Wrench term: ``lambda_wrench`` × the squared net wrench (over ``wrench_force_n``²) of each
    finger within ``wrench_active_m`` pushing ``wrench_force_n`` along the surface normal at its
    touch point plus a tangential force (decision variables) in the pyramid of μ
    ``wrench_friction``. Repair: a grasp whose balanced grip leaves a relative residual ≥
    ``repair_residual`` (0: never) is solved again from where it ended (``repair_max_outer``
    linearizations, up to ``repair_max_outer_recovery`` while the exact check finds penetration)
    with ``lambda_wrench`` = ``repair_lambda_wrench`` and no opposition term, and replaced if
    that grip balances better without leaving the hand deeper in itself.

    Retry: a grasp that does not end ``ok`` with a relative residual below ``retry_residual``
    (0: never) is refined once more (solve, retreat, repair, as the first time; the proximity
    term still to the prior) with ``lambda_opposition`` = the first of ``retry_oppositions``,
    starting from the grasp kept so far when that ended ``ok`` (``retry_start`` ``"kept"``; else,
    or with ``"prior"``, from the prior), and the retry is kept if it
    ends ``ok`` and its grip balances better (or the grasp kept so far did not end ``ok``); while
    the grasp kept still does not balance below ``retry_residual``, the next weight is tried the
    same way. Other weights settle on other contacts from the same start, and the attempt that
    balances is the one that holds: on the CVAE's samples of the 65 validation objects (520
    grasps per seed, judged on the true mesh), refined grasps under a residual of 0.05 passed
    the judge 86–91 % of the time, those of 0.2 and more 7–10 %; with the retries 81.3 / 76.3 /
    75.8 % of the refined grasps passed at seeds 0 / 1 / 2 against 75.4 / 66.0 / 66.7 % without,
    for about 1.9× the IPOPT iterations (bench_prior.py, docs/refinement.md), each retry
    starting from the prior; from the grasp kept, 84.0 / 77.7 / 76.2 % for 13–16 % fewer IPOPT
    iterations (62.6 / 80.1 / 86.8 per refined grasp against 74.1 / 91.7 / 98.7); with a third
    retry at 300, 84.6 / 80.6 / 76.3 % (68.3 / 88.4 / 95.6 iterations). A weight equal to
    ``lambda_opposition`` is skipped (the same solve); () turns the retries off as 0 does.
    """

    contact_threshold_m: float = 0.02
    lambda_ce: float = 20.0
    lambda_d: float = 1.0
    proximity_scale_m: float = 0.01
    proximity_scale_rad: float = 0.1
    lambda_touch: float = 10.0
    touch_scale_m: float = 0.01
    touch_links: str = "finger"
    touch_gap_m: float = 0.004
    lambda_opposition: float = 10.0
    lambda_wrench: float = 0.0
    wrench_force_n: float = 2.0
    wrench_friction: float = 0.5
    wrench_active_m: float = 0.02
    epsilon_m: float = 0.001
    solver_margin_m: float = 0.0005
    grasp_clearance_m: float = 0.0005
    activation_m: float = 0.02
    penetration_slots_per_body: int = 3
    max_key_points: int = 12
    plane_dedup_cos: float = 0.95
    lambda_slack: float = 1.0e4
    self_slots: int = 6
    self_epsilon_m: float = 0.001
    max_outer: int = 2
    max_outer_recovery: int = 12
    squeeze_search_rad: float = 0.5
    squeeze_search_steps: int = 10
    squeeze_touch_m: float = 0.0001
    squeeze: str = "balanced"
    squeeze_force_n: float = 3.0
    squeeze_kp: float = 5.0
    squeeze_friction: float = 0.5
    squeeze_cone_edges: int = 8
    squeeze_contact_gap_m: float = 0.004
    squeeze_regularization: float = 0.2
    squeeze_sync_ratio: float = 0.5
    repair_residual: float = 0.1
    repair_lambda_wrench: float = 100.0
    # 1 rather than 2 (with the IPOPT stopping rule below): on the Allegro benchmark judged
    # success 64.0 % against 64.4 % with a 21 % lower median time (528 seeds). LEAP loses more
    # (42.9 % against 45.4 % with 2, two draws of 120 seeds): its default is 2 (HAND_DEFAULTS)
    repair_max_outer: int = 1
    repair_max_outer_recovery: int = 12
    retry_residual: float = 0.05
    retry_oppositions: tuple[float, ...] = (30.0, 100.0, 300.0)
    retry_start: str = "kept"
    pregrasp_tries: tuple[tuple[float, float], ...] = ((0.05, 0.0), (0.05, 0.005), (0.1, 0.01), (0.2, 0.02), (0.3, 0.02), (0.5, 0.04), (0.8, 0.06), (1.2, 0.10))
    pregrasp_path_checks: int = 3
    # a grasp the first solve leaves in the object is solved once more from the first of these
    # (opening rad, back-off m) starts that is free of the object: the prior opened and backed
    # off along -palm normal, the prior's own proximity term unchanged; () turns it off
    retreat_tries: tuple[tuple[float, float], ...] = ((0.1, 0.01), (0.2, 0.02), (0.3, 0.03), (0.5, 0.05), (0.8, 0.08), (1.2, 0.12), (1.5, 0.2))
    # 3 cm / 0.3 rad rather than 2 cm / 0.2 rad: judged success 64.0 % against 61.6 % on the
    # Allegro benchmark (528 seeds, 60.5 against 61.5 IPOPT iterations) and 48.3 % against
    # 41.7 % on LEAP (120 seeds; one of them left penetrating, against none)
    trust_translation_m: float = 0.03
    trust_rotation_rad: float = 0.3
    trust_joint_rad: float = 0.3
    step_tolerance: float = 1.0e-3
    ipopt_tol: float = 1.0e-3
    ipopt_constr_viol_tol: float = 1.0e-6
    ipopt_max_iter: int = 60
    # 8 rather than 0 (off): on the Allegro benchmark (528 seeds, both in one run) a 10 % lower
    # median time (151 against 168 ms, at 2.2 ms per IPOPT iteration; 41.8 against 46.4 IPOPT
    # iterations per grasp), judged success 62.1 % against 62.7 % (33 grasps gained, 36 lost),
    # cases 90.3 % both; 5: 12 % lower, but 61.4 % and cases 84.7 %
    ipopt_first_max_iter: int = 8
    ipopt_mu_init: float = 0.01
    ipopt_mu_strategy: str = "adaptive"
    # stopping at the first acceptable iterate of an objective scaled by 0.1: 11.4 instead of
    # 13.1 IPOPT iterations per solve (82 recorded solves); on the benchmark together with
    # repair_max_outer 1: 46.1 instead of 60.4 iterations per grasp, judged success 64.0 %
    # against 64.4 %, judged penetration ≤ 1 mm 99.2 % against 99.4 %, cases 90.3 % both
    ipopt_acceptable_tol: float = 1.0e-2
    ipopt_acceptable_iter: int = 1
    ipopt_obj_scaling: float = 0.1
    ipopt_warm_start: bool = True
    ipopt_extra: tuple[tuple[str, object], ...] = ()
    jit: bool | str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "ipopt_extra", tuple(tuple(kv) for kv in self.ipopt_extra))  # hashable
        object.__setattr__(self, "pregrasp_tries", tuple(tuple(float(v) for v in kv) for kv in self.pregrasp_tries))
        if not self.pregrasp_tries or any(len(kv) != 2 or min(kv) < 0 for kv in self.pregrasp_tries):
            raise InvalidConfig("pregrasp_tries must be (opening rad, back-off m) pairs, both >= 0")
        object.__setattr__(self, "retreat_tries", tuple(tuple(float(v) for v in kv) for kv in self.retreat_tries))
        object.__setattr__(self, "retry_oppositions", tuple(float(v) for v in self.retry_oppositions))
        if any(not v >= 0 for v in self.retry_oppositions):
            raise InvalidConfig(f"retry_oppositions must be opposition weights >= 0; got {self.retry_oppositions}")
        if self.retry_start not in ("prior", "kept"):
            raise InvalidConfig(f"retry_start must be 'prior' or 'kept'; got {self.retry_start!r}")
        if any(len(kv) != 2 or min(kv) < 0 for kv in self.retreat_tries):
            raise InvalidConfig("retreat_tries must be (opening rad, back-off m) pairs, both >= 0 (or empty: no retreat)")
        for name in ("contact_threshold_m", "proximity_scale_m", "proximity_scale_rad", "touch_scale_m", "epsilon_m",
                     "activation_m", "trust_translation_m", "trust_rotation_rad", "trust_joint_rad", "step_tolerance",
                     "ipopt_tol", "ipopt_constr_viol_tol", "ipopt_acceptable_tol", "ipopt_obj_scaling", "wrench_force_n", "wrench_friction", "wrench_active_m",
                     "squeeze_force_n", "squeeze_kp", "squeeze_friction", "squeeze_contact_gap_m", "squeeze_regularization"):
            if not getattr(self, name) > 0:
                raise InvalidConfig(f"{name} must be > 0; got {getattr(self, name)}")
        for name in ("lambda_ce", "lambda_d", "lambda_touch", "lambda_opposition", "lambda_wrench", "lambda_slack", "solver_margin_m",
                     "self_epsilon_m", "grasp_clearance_m", "squeeze_touch_m", "repair_residual", "repair_lambda_wrench",
                     "squeeze_sync_ratio", "retry_residual"):
            if getattr(self, name) < 0:
                raise InvalidConfig(f"{name} must be >= 0; got {getattr(self, name)}")
        if self.solver_margin_m >= min(self.epsilon_m, self.self_epsilon_m):
            raise InvalidConfig("solver_margin_m must be smaller than epsilon_m and self_epsilon_m")
        if int(self.pregrasp_path_checks) < 0:
            raise InvalidConfig("pregrasp_path_checks must be >= 0")
        for name in ("penetration_slots_per_body", "max_key_points", "max_outer", "max_outer_recovery", "ipopt_max_iter", "repair_max_outer", "repair_max_outer_recovery",
                     "squeeze_search_steps"):
            if int(getattr(self, name)) < 1:
                raise InvalidConfig(f"{name} must be >= 1")
        if self.touch_links not in ("finger", "pad"):
            raise InvalidConfig(f"touch_links must be 'finger' or 'pad'; got {self.touch_links!r}")
        if self.squeeze not in ("balanced", "delta"):
            raise InvalidConfig(f"squeeze must be 'balanced' or 'delta'; got {self.squeeze!r}")
        if int(self.squeeze_cone_edges) < 3:
            raise InvalidConfig("squeeze_cone_edges must be >= 3")
        if not isinstance(self.ipopt_warm_start, bool):
            raise InvalidConfig(f"ipopt_warm_start must be True or False; got {self.ipopt_warm_start!r}")
        if not (isinstance(self.jit, bool) or self.jit == "auto"):
            raise InvalidConfig(f"jit must be True, False or 'auto'; got {self.jit!r}")
        if int(self.ipopt_first_max_iter) < 0:
            raise InvalidConfig("ipopt_first_max_iter must be >= 0 (0: the first solve runs to ipopt_max_iter)")
        if int(self.ipopt_acceptable_iter) < 0:
            raise InvalidConfig("ipopt_acceptable_iter must be >= 0 (0: no acceptable stop)")
        if self.ipopt_mu_strategy not in ("adaptive", "monotone"):
            raise InvalidConfig("ipopt_mu_strategy must be 'adaptive' or 'monotone'")
        if not -1.0 <= self.plane_dedup_cos <= 1.0:
            raise InvalidConfig(f"plane_dedup_cos must be a cosine in [-1, 1]; got {self.plane_dedup_cos}")
        if self.self_slots < 0:
            raise InvalidConfig("self_slots must be >= 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def for_hand(cls, hand, fields: dict | None = None) -> "RefineConfig":
        """The defaults for ``hand`` (a HandModel or its name; :data:`HAND_DEFAULTS`), with
        ``fields`` (as for :meth:`from_dict`) over them."""
        name = hand if isinstance(hand, str) else hand.name
        return cls.from_dict({**HAND_DEFAULTS.get(name, {}), **(fields or {})})

    @classmethod
    def from_dict(cls, fields: dict) -> "RefineConfig":
        """The config of :meth:`to_dict`'s form (e.g. read from JSON; missing fields keep their
        defaults). Unknown fields and values of the wrong kind raise InvalidConfig."""
        if not isinstance(fields, dict):
            raise InvalidConfig(f"a RefineConfig is given as a mapping of field names to values; got {type(fields).__name__}")
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise InvalidConfig(f"unknown RefineConfig field(s): {', '.join(unknown)}")
        try:
            return cls(**fields)
        except InvalidConfig:
            raise
        except (TypeError, ValueError) as e:  # e.g. a string where a number belongs
            raise InvalidConfig(f"bad RefineConfig value: {e}") from None
