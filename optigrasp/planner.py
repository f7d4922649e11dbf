"""``plan_grasp(cloud)``: the planner's front door.

    grasps = optigrasp.plan_grasp(cloud)          # (N, 3) array or a cloud/mesh file, metres
    grasps.status                                 # "verified" first, then what failed and why

The stages, each timed (``grasps.meta["seconds"]``):

1. **input**: the cloud is read (:func:`optigrasp.cloud_io.read_cloud` for a file) and validated
   (:class:`~optigrasp.cloud.PointCloud`), and its stray points are dropped
   (``stray_spacing_factor``, :func:`optigrasp.cloud.stray_points`);
2. **view**: ``view="auto"`` scores how much of the cloud is visible from the camera's side, −z
   (:func:`optigrasp.views.camera_view_score`: a single view comes in its camera frame, as
   completion needs) and calls it a single view above ``SINGLE_VIEW_THRESHOLD``;
   ``view="partial"`` or ``"complete"`` says so instead;
3. **completion** (single views only): the view, in its camera frame (z away from the camera),
   is completed (``completion="learned"``: :func:`optigrasp.prior.completion.complete_cloud`;
   ``"extrude"``, ``"mirror"``: geometric guesses; ``"none"``: planned on as it is); the view's
   own points are kept beside the completion's, the completed points the camera would have seen
   are dropped (``completion_carve_m``), those far from the view moved out
   (``completion_margin_m``), the grasp keeps ``partial_clearance_m`` from the completed
   geometry instead of ``grasp_clearance_m``, and verification allows the object
   ``partial_verify_tolerance`` of the judge's limits instead of ``verify_tolerance``;
4. **geometry**: :meth:`ObjectGeometry.from_cloud` (surface normals, convex pieces);
5. **prior**: ``candidates`` × ``num_grasps`` coarse grasps from the CVAE (``prior="cvae"``,
   :class:`optigrasp.prior.GraspPrior`) or the sampling baseline (``prior="sampling"``);
6. **refine**: the NLP (``refine="nlp"``), the learned refinement network
   (``"learned"``: :class:`optigrasp.prior.refine_net.LearnedRefiner`, ``learned_steps`` steps),
   the learned steps as the NLP's starting point (``"learned+nlp"``), or nothing (``"none"``);
7. **verify**: each refined grasp replayed in MuJoCo against the cloud's geometry
   (``verify="mujoco"``, the fc protocol), or not (``verify=None``).

Stages 1–4 are :func:`planning_cloud`: what the grasps are planned on. Its result, given to
:func:`plan_grasp` as the cloud, is planned on without running them again (e.g. to draw the
grasps on what they were planned on).

**A support plane** (``support_plane=(a, b, c, d)``, the table ``a x + b y + c z + d = 0`` under
the object in the cloud's frame, (a, b, c) toward the object; :class:`~optigrasp.support.SupportPlane`):
the hand may not reach below it. Completed and widened points below it are dropped (the hidden
side of an object does not go through its table); of ``support_oversample`` times the candidates
(``PlanConfig.support_prior``: from a CVAE that reads the plane),
those whose hand reaches more than ``support_reject_depth_m`` below it are not refined and the
others start lifted clear of it, with up to ``support_extra_rounds`` more rounds drawn; the NLP
keeps every collision geom above it
(``ObjectGeometry.with_support``), the pregrasp's way is searched and checked against it; and a
refined grasp whose motion as the judge plays it (pregrasp, the way, grasp, squeeze) still
reaches more than the NLP's ``epsilon_m`` below it is not replayed (status ``below_support``).
Verification itself runs without the table (the fc protocol has none).

Candidates are refined one at a time, in order, and each one the refinement calls ok is
replayed (one whose grip residual is at or above ``PlanConfig.count_residual``, 0.03, only after
the loop, best residual first, if too few grasps were verified), until ``num_grasps`` distinct
grasps are verified (with a grip residual below ``count_residual``), the candidates run out (after
``extra_rounds`` more draws from the prior), or ``time_budget_s`` has passed (the candidates under
way finish; the first always runs). With ``workers`` > 1 a pool of processes works on the next
candidates while the results are read in order, so the plan stops at the same candidate and
returns the same grasps as with one. The grasps returned are ranked:
verified first, then those that held on the planned geometry only (``_elsewhere`` below), then
refinement status ok, then by grip residual (``score`` = −grip residual); a
grasp whose wrist lies within ``duplicate_m`` and ``duplicate_deg`` of a better one is dropped.
Status of each: ``verified`` (passed the judge), ``failed_<reason>`` (the judge's reason:
``dropped``, ``initial_penetration``, ``unstable``; ``failed_<reason>_elsewhere``: it held on the
planned geometry but not on another guess at a single view's hidden side,
``partial_verify_depth_scales``, ``partial_verify_rolls_deg``), ``too_close`` (refined ok, but the grasp's
posture comes within ``min_clearance_m`` of the cloud's geometry, and opening its fingers by up to
``reopen_rad`` does not clear it), or the refinement's status
(``penetration``, ``no_contact``, ``solver_failed``: such grasps are not replayed, as they rank
below every ok one; ``ok`` when not verified; ``learned`` after the learned steps alone,
``unrefined`` with no refinement; ``below_support``: see the support plane above).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import numpy as np

from optigrasp.checks import check_count, check_workers
from optigrasp.cloud import PointCloud
from optigrasp.errors import InvalidConfig, InvalidPointCloud

__all__ = ["plan_grasp", "PlanConfig", "PRIORS", "REFINERS", "VIEWS", "COMPLETIONS"]

PRIORS = ("cvae", "sampling")
REFINERS = ("nlp", "learned", "learned+nlp", "none")
VIEWS = ("auto", "complete", "partial")
COMPLETIONS = ("learned", "extrude", "mirror", "none")  # optigrasp.prior.completion.complete_view


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    """Settings of :func:`plan_grasp` beyond its arguments.

    Attributes:
        candidates: prior samples drawn per grasp asked for.
        extra_rounds: how many times more candidates are drawn (``candidates`` per grasp asked
            for again, with seeds derived from the plan's) when those drawn are used up with
            fewer distinct verified grasps than asked for (with ``verify``). Default 4: on complete
            clouds of the 65 validation objects (4 grasps each, judged on the true mesh) two rounds
            verified the returned grasps 97.3 % of the time against 89.6 % without, and they held
            on the true mesh 90.8 % of the time against 86.5 % (an unverified grasp held only one
            time in four), for about 15 % more time; complete clouds now need no third round (the
            same figures with 4 as with 2), single views do: with 4 rather than 2, 98.8 against
            95.8 % of their returned grasps verified (seed 0) and 84.7 against 84.1 % held on the
            true mesh (seeds 0-2) for a tenth more candidates (docs/planner.md).
        sampling_attempts: annotation attempts per grasp asked for (``prior="sampling"``).
        count_residual: with verification, the loop stops at ``num_grasps`` distinct verified
            grasps whose grip residual is below this (the refinement's; a grasp without one
            counts); a grasp at or above it is replayed only after the loop, best residual
            first, while fewer than ``num_grasps`` are verified, and ranks after the others by
            its residual (None: every grasp is replayed in turn and counts). A verified plan
            also refines with it as ``retry_residual`` (unless ``refine_fields`` or the fields
            below set that), since a grasp that ends at or above it cannot count. Default 0.03: on
            the 65 validation objects (4 grasps each, judged on the true mesh) complete clouds
            96.2 / 94.6 / 91.9 % at seeds 0 / 1 / 2 against 94.2 / 93.5 / 88.8 % with every
            verified grasp counted (32 training objects 96.1 against 95.3 %), for about 30 %
            more candidates per grasp; single views 83.8 / 85.0 / 85.4 % against 82.7 / 83.5 /
            83.8 % (training objects, seeds 0 / 1: 78.9 / 86.7 % against 81.2 / 84.4 %), for
            10–20 % more (docs/planner.md). Retrying below it rather than the refinement's 0.05:
            over 1,036 grasps each (the 65 validation objects at seeds 0 / 1 / 2, 32 training
            objects at seeds 0 / 1) single views held 873 either way for 15 % fewer candidates
            and 5 % fewer IPOPT iterations per grasp, complete clouds (validation seeds 0 / 1 /
            2, training seed 0) 857 against 858 of 908 for 11 % fewer candidates and 2 % fewer
            iterations (docs/planner.md).
        duplicate_m, duplicate_deg: a grasp whose wrist is within both of a better one's is a duplicate.
        refine_fields: RefineConfig fields over the hand's defaults (``RefineConfig.for_hand``),
            as (name, value) pairs. Default: the grasp kept 1.5 mm clear of the cloud's geometry
            (``grasp_clearance_m``, against the NLP's own 0.5 mm; the squeeze still closes to
            contact), since a cloud's geometry only approximates the object between its points,
            with ``min_clearance_m`` below as the check after the NLP. On complete clouds of the 65
            validation objects (4 grasps each, judged on the true mesh) 1.5 mm held 92.7 / 92.7 /
            91.9 % of the time at seeds 0 / 1 / 2 against 88.5 / 88.1 / 89.6 % at 3 mm (1 mm:
            92.3 %, 2 mm: 90.8 %, seed 0), on 32 training objects 86.7 / 94.5 % against 90.6 /
            90.6 %: 92.0 against 89.2 % pooled over 1,036 grasps, 99.3 against 99.4 % within 1 mm
            of the true mesh, with 13 % fewer candidates per returned grasp (docs/planner.md); and a squeeze
            that pushes each finger with 8 N rather than the NLP's 3 N (``squeeze_force_n``): the
            cloud's geometry (a completion's above all) misplaces the surface by millimetres, and a
            squeeze that stops at 3 N closes too little to reach the true surface when it lies
            deeper. On the 65 validation objects (4 grasps each, judged on the true mesh) it
            raised success from 47.3 % to 61.5 % on single views and from 74.6 % to 84.6 % on
            complete clouds; on single views of 32 training objects from 49.2 % to 61.7 %; 6 N
            and 10 N did as well, 15 N worse (fingers slam; docs/planner.md). ``refine()`` on a
            true mesh keeps 3 N (there 8 N gave no gain: 73.3 % against 75.4 %, bench_prior.py).
        complete_refine_fields: RefineConfig fields over ``refine_fields`` for a complete cloud
            whose grasps are verified (``verify="mujoco"``), as (name, value) pairs. Default: no
            repair solve (``repair_residual`` 0). ``refine()`` alone needs the repair, a second
            solve with the wrench term for a grasp whose grip does not balance (62.1 against
            54.0 % judged, docs/refinement.md); a verified plan replaces a candidate that fails
            instead, and without the repair a candidate's refinement took 0.090 s against 0.142 s
            (the 65 validation objects, seed 1). Complete clouds of the 65 validation objects
            held on the true mesh 91.2 / 90.4 / 89.2 % of the time at seeds 0 / 1 / 2 against
            91.5 / 91.5 / 88.1 % with it, of 32 training objects 90.6 % against 89.8 % (90.3 %
            either way pooled over 908 grasps, 98.6 against 98.9 % within 1 mm of the true mesh),
            in 16–23 % less time per grasp; LEAP 91.7 against 94.4 % (one grasp of 36) in 4 %
            less, Shadow the same grasps. Single views keep the repair (without it 74.1 against
            76.5 % pooled over 648 grasps: docs/planner.md). Complete clouds keep the
            refinement's retries (``retry_residual``, more solves with a stronger opposition
            term for a grasp whose grip does not balance): 91.5 / 92.7 / 91.9 % at seeds 0 / 1
            / 2 against 94.2 / 88.5 / 88.8 % without them (718 against 706 of 780 grasps), for
            1.92–2.68 candidates per grasp against 2.75–3.52 (retrying below 0.05, before
            ``count_residual`` set it).
        partial_refine_fields: RefineConfig fields over ``refine_fields`` for a completed single
            view whose grasps are verified. Default: none (the refinement's retries, each from
            the grasp kept, below ``count_residual``). With them below 0.05, the refinement's own
            default, single views of the 65 validation objects held 82.7 / 83.5 / 83.8 %
            at seeds 0 / 1 / 2 against 78.5 / 84.6 / 78.1 % with ``(("retry_residual", 0.0),)``
            (the default before the retries started from the grasp kept, when they gained
            nothing there), 81.2 against 74.2 % on 32 training objects, for 19 % fewer candidates and 36 % more IPOPT iterations per
            returned grasp, about a fifth more seconds (docs/planner.md).
        partial_clearance_m: ``grasp_clearance_m`` for a completed single view. Default 1.5 mm
            (the completion's error, ~3 mm Chamfer, already keeps many hidden-side contacts off the
            true surface, and a wide clearance adds to it; complete clouds take the same 1.5 mm). With
            the 8 N squeeze, single views held on the true mesh 66.9 % of the time at 1.5 mm
            against 61.9 % at 0.5 mm (58.8 % at 3 mm) on the 65 validation objects, 62.1 against
            62.9 % on views of every 2nd one, 68.0 against 64.8 % on 32 training objects: 66.0
            against 62.9 % pooled over the 520 grasps; within 1 mm of the true mesh 94.2 / 95.5 /
            91.4 % against 93.1 / 90.9 / 90.6 % (docs/completion.md).
        completion_margin_m: where a completed single view is uncertain — far from every observed
            point — its surface is moved out along its normals by up to this much (in full at
            ``completion_margin_reach_m`` from the view's points and beyond, in proportion nearer;
            the view's own points stay), so the grasp keeps clear of what the view did not see.
            Default 1.5 mm: with the 8 N squeeze, single views of the 65 validation objects held on
            the true mesh 63.1 % of the time against 61.2 % at 0 (within 1 mm of it 92.7 % against
            90.0 %; 3 mm: 60.8 %), of 32 training objects 69.5 % against 63.3 % (docs/completion.md).
            0 leaves the completion as it is.
        completion_margin_reach_m: distance from the observed points at which the margin is whole.
        completion_carve_m: a completed single view loses the points the camera would have seen
            (:func:`carve_view`, before the margin): those whose (x, y) lies farther than this
            from every observed point's (beside the view's outline, seen along z) or that lie
            more than this in front of the nearest observed point. The network's points beside
            the outline (1.6 % of them) lay 2–14 mm outside the true surface on average.
            Default 4 mm: single views of the 65 validation objects (verified at the protocol's
            limits, before ``partial_verify_tolerance``) held on the true mesh
            71.5 / 62.7 / 60.4 % of the time at seeds 0 / 1 / 2 against 60.8 / 60.0 / 56.5 %
            without (2.5 mm: 67.7 / 59.2 %; 6 mm: 64.2 / 58.5 %, seeds 0 / 1), of 32 training
            objects 61.7 / 59.4 / 55.5 % against 66.4 / 51.6 / 53.1 % at seeds 0 / 1 / 2: 62.9
            against 58.4 % pooled over 1,164 grasps, within 1 mm of the true mesh 92.6 against
            93.0 % (docs/completion.md).
            It reads the view as seen from far (along z, no perspective): where an object widens
            away from a near camera, its hidden side may reach beyond the outline by up to its
            offset from the axis × its depth behind the outline / the camera's distance (5 mm for
            5 cm and 5 cm at 0.5 m), and is carved there too. 0: no carve.
        min_clearance_m: a grasp the NLP calls ok whose posture (every collision geom of the hand)
            still comes closer than this to the cloud's geometry is not replayed; it ranks with the
            grasps the refinement did not call ok, as ``too_close``. The NLP asks for
            ``grasp_clearance_m`` but may end short of it (the constraint is elastic), and the
            cloud's geometry lies up to millimetres inside the true surface between its points.
            Default 0.5 mm: on complete clouds of the 65 validation objects (4 grasps each, judged
            on the true mesh) 99.2 % of the grasps were within 1 mm of the true mesh against 97.3 %
            without (success 88.5 against 89.2 %: two grasps); on single views 94.6 against
            94.2 % (success 68.1 against 66.9 %; docs/planner.md). 0: no check.
        surface_offset_m: a cloud planned on as it is (not completed) has its points moved out
            along their normals by this much before its geometry is built, so the NLP, the
            clearance check and verification all see a surface this much outside the points. A
            cloud's solid lies inside the object the judge collides: between its points, across
            edges and corners (a box's 2048 samples cut its edges by up to 3 mm), and where the
            judge's convex pieces (coacd's, as DexGraspBench's) bridge a concave surface (0.6 mm
            outside a blob's mesh at the median). Default 0.3 mm: on complete clouds of the 65
            validation objects (4 grasps each, judged on the true mesh) 94.2 / 88.5 / 88.8 % held
            at seeds 0 / 1 / 2 against 90.8 / 90.8 / 90.0 % without (706 of 780 either way), 99.9
            against 98.3 % within 1 mm of the true mesh (1 grasp deeper against 13), with 5 %
            fewer candidates per grasp (3.15 against 3.30); on 32 training objects 91.4 % either
            way, 100 against 99.2 % within 1 mm, 2.90 against 3.12 candidates; 0.6 mm: 89.6 %,
            99.7 % (docs/planner.md). A completed view keeps its margin instead (0.3 mm more on it
            held 77.1 against 79.4 %, seeds 0 and 1). 0: the points as they are. The normals are
            ``cloud_normals``', of which a share points in (docs/objects.md): those points move
            in, and the solid grows where the others move out.
        orientation_dilations: ``CloudGeometryConfig.orientation_dilations`` for every geometry
            and every normal estimate of a plan (the cloud's, a completed view's and its other
            guesses'). 1 (the default) orients a cloud's normals by a shell that one dilation
            leaves open on randomly sampled clouds, so a share of them point in; 2 closes it
            (docs/objects.md). The margins above were chosen with 1.
        reopen_rad, reopen_clearance_m: a grasp that comes within ``min_clearance_m`` has its
            fingers opened instead, when that clears it: each finger within
            ``reopen_clearance_m`` of the cloud's geometry is opened (its closing joints, in steps
            of 0.01 rad, up to ``reopen_rad``) until it clears that, the rest of the hand must
            already clear ``min_clearance_m``, and the opened fingers must not overlap
            (:meth:`~optigrasp.solvers.refine.Refiner.open_to_clearance`); the squeeze and the
            pregrasp stay as refined. Defaults 0.15 rad and 1 mm: on complete clouds of the 65
            validation objects (4 grasps each, judged on the true mesh) 90.8 / 90.8 / 90.0 % held
            at seeds 0 / 1 / 2 against 91.2 / 90.4 / 89.2 % without (within 1 mm 98.5 / 97.7 /
            98.8 % against 98.5 / 98.1 / 98.8 %), with 4–5 % fewer candidates per grasp (3.15 /
            3.39 / 3.37 against 3.29 / 3.53 / 3.56) and 4 % less time (both versions object by
            object in one process); single views 80.0 / 78.8 % against 80.0 / 78.1 % (seeds 0 /
            1) for the same work (docs/planner.md). 0: no reopening.
        completion_checkpoint: a completion network's checkpoint (``completion="learned"``;
            default: the shipped one).
        verify_tolerance: share of the judge's limits (5 cm, 15°) that verification allows the
            object to move under the pushes. 1 (the default): the protocol's own. Verification
            runs on the cloud's geometry, not the true object: a grasp that holds there with room to
            spare holds on the true mesh more often. At 0.6 complete clouds of the validation
            objects held 95.0 / 95.0 % against 91.5 / 92.7 % (seeds 0 / 1) for 1.4–1.7× the
            candidates per grasp and up to 1.8× the time (docs/planner.md, "Tried and not kept").
        partial_verify_tolerance: ``verify_tolerance`` for a completed single view. Default 0.4
            (2 cm, 6°; the object's rotation is the binding limit): the hidden side is the
            network's guess, and of the grasps that held on it at the protocol's limits those
            that turned the object less held on the true mesh more often. Single views held on
            the true mesh 73.5 / 73.1 / 66.5 % of the time at seeds 0 / 1 / 2 against 71.5 / 62.7 /
            60.4 % at 1 on the 65 validation objects, 58.6 / 69.5 / 67.2 % against 61.7 / 59.4 /
            55.5 % on 32 training objects: 69.1 against 62.9 % pooled over 1,164 grasps (within
            1 mm of the true mesh 92.4 against 92.6 %), for 1.9× the candidates per grasp and
            40–70 % more seconds; 0.6 gave 66.2 % (1.4× the candidates), 0.3 69.4 % (2.5×;
            docs/completion.md).
        partial_verify_rolls_deg: other guesses at a single view's hidden side that a grasp must
            also hold on (``completion="learned"`` only): for each angle the view is completed
            rolled by it about the viewing axis (the network's guess changes with the roll), the
            completion rolled back, carved and widened like the first, and a grasp verified on the
            first is replayed on each (at ``partial_other_tolerance``); it is verified only if it
            holds on all. Default ``()``: none (measured in docs/completion.md).
        partial_verify_depth_scales: more guesses at a single view's hidden side, by its depth:
            for each factor the planned completion's points behind the seen surface (farther along
            the viewing axis than the observed point nearest them across it) are moved so that
            their depth behind it is scaled by the factor, then widened like the first; a grasp
            must also hold on each, as for the rolls, in the order given (a grasp stops at the first
            it fails on: the deeper guess, which fails more, goes first). Default (1.2, 0.8): single views held on the
            true mesh 80.0 / 78.1 / 70.8 % of the time at seeds 0 / 1 / 2 against 73.5 / 73.1 /
            66.5 % without on the 65 validation objects, 66.4 / 75.0 / 74.2 % against 58.6 / 69.5 /
            67.2 % on 32 training objects (74.8 against 69.1 % pooled over 1,164 grasps), for
            about twice the candidates and seconds per grasp; (0.8,) alone: 76.2 / 76.9 % at
            1.3× the candidates (docs/completion.md). ``()``: none.
        partial_other_tolerance: ``verify_tolerance`` on those other guesses (rolls, depth
            scales). Default 1: the protocol's limits.
        verify_settle_m, verify_settle_deg: verification ends a push, as held, once the object has
            moved less than this during each of two physics chunks in a row
            (``JudgeConfig.settle_m``; 0 pushes for the protocol's full 2 s). On 174 refined grasps of
            22 validation objects the verdicts at 0.5 mm / 0.5° per 0.2 s chunk were the protocol's
            in every case (also at 0.2 mm and 1 mm), in 48 % of its time (docs/judge.md).
        verify_chunk_steps: physics steps of verification's chunks (the protocol's: 50, 0.2 s);
            the push lasts as long (``hold_chunks`` scaled). Default 25 with half the settling
            distance above (0.25 mm / 0.25° per 0.1 s: the same speed of the object), so a push
            that holds ends after 0.3 s instead of 0.6 s: on 135 refined CVAE grasps of 17
            validation objects (complete clouds, the planner's verification friction) the same
            verdicts as at 50 steps in every case (and as without settling on all but one), in
            71 % of the time (13.8 against 19.4 s; docs/judge.md); on single views of 33
            validation objects the same grasps and verdicts on the true mesh (62.9 %), verification
            in 19.6 s against 28.3 s. On the 240 borderline calibration grasps, made to sit on
            the judge's threshold, 98.8 % of the protocol's verdicts against 99.6 % at 50 steps.
        verify_settle_chunks: how many quiet chunks in a row end a push as held
            (``JudgeConfig.settle_chunks``). Default 2: at 1, the refined candidates of every 4th
            validation object (208, complete clouds) got the same verdicts in 13 % less
            verification time, but on the 240 borderline calibration grasps it gives the
            protocol's verdict on 97.9 % against 98.8 % (four held only with the shortcut;
            ``python benchmarks/bench_judge.py --workers 2 --settle 0.25,0.25,1``).
        verify_abort_beyond: verification fails a grasp as soon as its approach (the closing and
            the squeeze, before any push) has moved the object beyond this multiple of the limits
            it is verified at (``JudgeConfig.abort_beyond``; 0: it squeezes and pushes on, as the
            protocol does). Two of three candidates fail, nearly all by being pushed off in the
            squeeze (docs/planner.md). Default 1.5: on the 240 borderline calibration grasps the
            same verdicts as without in every case, at the protocol's limits and at 0.4 of them,
            in 7 and 26 % less time (at 1: 4 verdicts of 240 differ, objects turned 15–20° in the
            squeeze and back under 15°).
        verify_fields: JudgeConfig fields over the protocol's for verification (after the
            tolerance and the settling above), as (name, value) pairs. Default: sliding friction
            0.4 instead of the protocol's 0.6, so that only grasps that hold with a margin pass:
            the cloud's geometry is not the object's, and a grip that holds on it at 0.6 only
            just may slip on the true object. On complete clouds of the 65 validation objects
            (4 grasps each, judged on the true mesh at 0.6) it raised success from 70.4 % to
            74.6 % (0.3: the same, slower); on single views 46.2 % to 47.3 % (docs/planner.md).
            ``()`` verifies with the protocol's own settings.
        learned_steps: steps of the learned refinement (1–3; ``refine="learned"``, ``"learned+nlp"``).
        refine_checkpoint: the learned refinement's checkpoint (default: the shipped one).
        prior_checkpoint: a CVAE checkpoint of the hand (``prior="cvae"``; default: the shipped one).
        support_prior, support_prior_checkpoint: with a support plane and ``support_prior=True``,
            draw the candidates from a CVAE that reads it (trained with ``optigrasp train cvae
            --support``): the checkpoint given, else ``prior_checkpoint`` if it reads one, else the
            hand's shipped one (``assets/checkpoints/cvae_<hand>_support.pt``) when
            ``prior_checkpoint`` is not given and the hand ships it. Off by default: on the 65
            validation objects on tables it held as many grasps as the screened plain prior
            (complete clouds and single views alike) for more candidates per grasp, since fewer of
            its samples are screened out and more rounds are tried on hard objects (docs/planner.md,
            "On a table"). A ``prior_checkpoint`` that reads a plane is always given it.
        stray_spacing_factor: a point whose second-nearest neighbour lies farther than this many
            times the cloud's spacing, or one of a group of fewer than 5 points that nothing
            else comes that near, is a stray (a flying pixel, a segmentation leftover) and is
            dropped before planning (:func:`optigrasp.cloud.stray_points`; 0 keeps every point;
            ``meta["stray_points_dropped"]`` says how many went). Every grasp keeps clear of every
            point it is given, so a stray a few centimetres off the surface is an obstacle that
            is not there. Single views of the 65 validation objects (seed 0) held on the true
            mesh 37.3 % of the time without the filter and 74.6 % with it when 1 % of their
            points were strays, uniform in the view's box grown by 2 cm, 39.2 and 77.7 % with
            flying pixels at the outline; complete clouds with 1 % strays 34.6 and 91.2 %.
            2048 samples of a surface lose no point to it; a depth view loses a few of its
            sparsest, at a grazing outline (0.05 % of the views' points): clean single views held
            78.5 / 84.6 / 78.1 % at seeds 0 / 1 / 2 with it against 80.4 / 86.5 / 77.7 % without
            (docs/planner.md).
        support_reject_depth_m, support_oversample, support_extra_rounds: with a support plane
            the CVAE draws ``support_oversample`` times the candidates; those whose hand reaches
            deeper than ``support_reject_depth_m`` below the plane are dropped (None: none is),
            the first ``candidates`` × ``num_grasps`` of the others kept, each lifted along the
            plane's normal until it clears the plane by 2 mm; and up to ``support_extra_rounds``
            more rounds are drawn instead of ``extra_rounds``. The plain CVAE knows no table: of
            its samples on objects standing in a stable pose, a few per cent keep the hand above
            the table on tall ones and none on flat ones; the table-aware one (``support_prior``)
            a quarter to a third (docs/planner.md, "On a table"; docs/prior.md). Defaults
            3 cm, 4 and 5: on the 65 validation objects on tables, 5 rounds instead of 2 held
            82.3 against 75.2 % of complete clouds' grasps and 66.5 against 57.7 % of single
            views', for 1.4 times the time per grasp; without the lift, keeping only candidates
            within 1 cm of the plane, 2 of 5 objects (every 16th) got no grasp at all.
    """

    candidates: int = 4
    extra_rounds: int = 4
    sampling_attempts: int = 40
    count_residual: float | None = 0.03
    duplicate_m: float = 0.01
    duplicate_deg: float = 15.0
    refine_fields: tuple = (("grasp_clearance_m", 0.0015), ("squeeze_force_n", 8.0))
    complete_refine_fields: tuple = (("repair_residual", 0.0),)
    partial_refine_fields: tuple = ()
    partial_clearance_m: float = 0.0015
    completion_margin_m: float = 0.0015
    completion_margin_reach_m: float = 0.02
    completion_carve_m: float = 0.004
    min_clearance_m: float = 0.0005
    surface_offset_m: float = 0.0003
    orientation_dilations: int = 1
    reopen_rad: float = 0.15
    reopen_clearance_m: float = 0.001
    completion_checkpoint: str | None = None
    verify_tolerance: float = 1.0
    partial_verify_tolerance: float = 0.4
    partial_verify_rolls_deg: tuple = ()
    partial_verify_depth_scales: tuple = (1.2, 0.8)
    partial_other_tolerance: float = 1.0
    verify_settle_m: float = 0.00025
    verify_settle_deg: float = 0.25
    verify_chunk_steps: int = 25
    verify_settle_chunks: int = 2
    verify_abort_beyond: float = 1.5
    verify_fields: tuple = (("friction", (0.4, 0.02)),)
    learned_steps: int = 2
    refine_checkpoint: str | None = None
    prior_checkpoint: str | None = None
    support_prior: bool = False
    support_prior_checkpoint: str | None = None
    stray_spacing_factor: float = 5.0
    support_reject_depth_m: float | None = 0.03
    support_oversample: int = 4
    support_extra_rounds: int = 5

    def __post_init__(self):
        if not (self.stray_spacing_factor == 0 or 2 <= self.stray_spacing_factor <= 100):
            raise InvalidConfig(f"stray_spacing_factor must be 0 (keep every point) or in [2, 100]; got {self.stray_spacing_factor!r}")
        for name in ("candidates", "sampling_attempts"):
            check_count(name, getattr(self, name))
        for name in ("extra_rounds", "support_extra_rounds"):
            if not (isinstance(getattr(self, name), int) and 0 <= getattr(self, name) <= 10):
                raise InvalidConfig(f"{name} must be an integer in [0, 10]; got {getattr(self, name)!r}")
        value = self.count_residual
        if value is not None and (isinstance(value, bool) or not (isinstance(value, (int, float)) and value > 0)):
            raise InvalidConfig(f"count_residual must be a grip residual > 0 or None; got {value!r}")
        if not (self.duplicate_m >= 0 and self.duplicate_deg >= 0):
            raise InvalidConfig("duplicate_m and duplicate_deg must be >= 0")
        if not self.partial_clearance_m >= 0:
            raise InvalidConfig("partial_clearance_m must be >= 0")
        if not 0 <= self.min_clearance_m <= 0.01:
            raise InvalidConfig(f"min_clearance_m must be in [0, 0.01] m; got {self.min_clearance_m}")
        if not (isinstance(self.support_oversample, int) and 1 <= self.support_oversample <= 64):
            raise InvalidConfig(f"support_oversample must be an integer in 1..64; got {self.support_oversample!r}")
        if self.support_reject_depth_m is not None and not 0 <= self.support_reject_depth_m <= 1:
            raise InvalidConfig(f"support_reject_depth_m must be in [0, 1] m or None; got {self.support_reject_depth_m!r}")
        if not 0 <= self.surface_offset_m <= 0.005:
            raise InvalidConfig(f"surface_offset_m must be in [0, 0.005] m; got {self.surface_offset_m}")
        if not (isinstance(self.orientation_dilations, int) and 1 <= self.orientation_dilations <= 4):
            raise InvalidConfig(f"orientation_dilations must be an integer in 1..4; got {self.orientation_dilations!r}")
        if not 0 <= self.completion_margin_m <= 0.02:
            raise InvalidConfig(f"completion_margin_m must be in [0, 0.02] m; got {self.completion_margin_m}")
        for name in ("verify_tolerance", "partial_verify_tolerance", "partial_other_tolerance"):
            if not 0 < getattr(self, name) <= 1:
                raise InvalidConfig(f"{name} must be in (0, 1]; got {getattr(self, name)}")
        if not (0 <= self.reopen_rad <= 0.5 and 0 <= self.reopen_clearance_m <= 0.01):
            raise InvalidConfig(f"reopen_rad must be in [0, 0.5] rad and reopen_clearance_m in [0, 0.01] m; got {self.reopen_rad}, {self.reopen_clearance_m}")
        if not (self.verify_settle_m >= 0 and self.verify_settle_deg >= 0):
            raise InvalidConfig("verify_settle_m and verify_settle_deg must be >= 0")
        if not (self.verify_abort_beyond == 0 or self.verify_abort_beyond >= 1):
            raise InvalidConfig(f"verify_abort_beyond must be 0 (off) or >= 1; got {self.verify_abort_beyond}")
        if not (isinstance(self.verify_settle_chunks, int) and 1 <= self.verify_settle_chunks <= 20):
            raise InvalidConfig(f"verify_settle_chunks must be an integer in [1, 20]; got {self.verify_settle_chunks!r}")
        if not (isinstance(self.verify_chunk_steps, int) and 1 <= self.verify_chunk_steps <= 500):
            raise InvalidConfig(f"verify_chunk_steps must be an integer in [1, 500]; got {self.verify_chunk_steps!r}")
        for name, what, low, high in (("partial_verify_rolls_deg", "angles in degrees", -np.inf, np.inf),
                                      ("partial_verify_depth_scales", "factors in [0.25, 4]", 0.25, 4.0)):
            values = getattr(self, name)
            if not (isinstance(values, (tuple, list)) and len(values) <= 8
                    and all(isinstance(v, (int, float)) and np.isfinite(v) and low <= v <= high for v in values)):
                raise InvalidConfig(f"{name} must be a tuple of at most 8 {what}; got {values!r}")
            object.__setattr__(self, name, tuple(float(v) for v in values))
        if not 0 <= self.completion_carve_m <= 0.02:
            raise InvalidConfig(f"completion_carve_m must be in [0, 0.02] m; got {self.completion_carve_m}")
        if not self.completion_margin_reach_m > 0:
            raise InvalidConfig("completion_margin_reach_m must be > 0")
        if not (isinstance(self.learned_steps, int) and 1 <= self.learned_steps <= 3):
            raise InvalidConfig(f"learned_steps must be 1, 2 or 3; got {self.learned_steps!r}")
        if not isinstance(self.support_prior, bool):
            raise InvalidConfig(f"support_prior must be True or False; got {self.support_prior!r}")
        for name in ("completion_checkpoint", "refine_checkpoint", "prior_checkpoint", "support_prior_checkpoint"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, str(getattr(self, name)))
        from optigrasp.solvers.config import RefineConfig

        for name in ("refine_fields", "complete_refine_fields", "partial_refine_fields"):
            object.__setattr__(self, name, tuple((str(k), v) for k, v in dict(getattr(self, name)).items()))
        for extra in ((), self.complete_refine_fields, self.partial_refine_fields):  # a bad field fails here, before any work
            RefineConfig.from_dict({**dict(self.refine_fields), **dict(extra)})
        object.__setattr__(self, "verify_fields", tuple((str(k), tuple(v) if isinstance(v, list) else v) for k, v in dict(self.verify_fields).items()))
        if self.verify_fields:
            from optigrasp.evaluation.judge import JudgeConfig

            unknown = sorted(set(dict(self.verify_fields)) - {f.name for f in dataclasses.fields(JudgeConfig)})
            if unknown:
                raise InvalidConfig(f"verify_fields: {unknown} are not JudgeConfig fields")
            JudgeConfig(**dict(self.verify_fields))  # a bad value fails here, before any work

    def settled_judge_config(self, base=None):
        """``base`` (default: the protocol's JudgeConfig) in chunks of ``verify_chunk_steps``, the
        push as long, pushes ended once settled (``verify_settle_m``, ``verify_settle_deg``), and
        the test ended once the approach moved the object too far (``verify_abort_beyond``)."""
        from optigrasp.evaluation.judge import JudgeConfig

        base = base or JudgeConfig()
        hold_steps = base.hold_chunks * base.physics_steps_per_chunk
        return dataclasses.replace(base, physics_steps_per_chunk=self.verify_chunk_steps, hold_chunks=max(1, round(hold_steps / self.verify_chunk_steps)),
                                   settle_m=self.verify_settle_m, settle_deg=self.verify_settle_deg, settle_chunks=self.verify_settle_chunks,
                                   abort_beyond=self.verify_abort_beyond)

    def cloud_geometry_config(self):
        """The ``CloudGeometryConfig`` of every geometry and normal estimate of a plan."""
        from optigrasp.geometry import CloudGeometryConfig

        return CloudGeometryConfig(orientation_dilations=self.orientation_dilations)

    def verification_judge_config(self, partial: bool = False, other: bool = False):
        """The JudgeConfig of verification: :meth:`settled_judge_config` at ``verify_tolerance``
        (``partial_verify_tolerance`` for a completed single view, ``partial``;
        ``partial_other_tolerance`` for the other guesses at its hidden side, ``other``) of the
        protocol's limits, and ``verify_fields`` over it."""
        from optigrasp.evaluation.judge import JudgeConfig

        base = JudgeConfig()
        share = self.partial_other_tolerance if other else self.partial_verify_tolerance if partial else self.verify_tolerance
        limits = {"max_translation_m": share * base.max_translation_m, "max_rotation_deg": share * base.max_rotation_deg}
        return dataclasses.replace(self.settled_judge_config(base), **{**limits, **dict(self.verify_fields)})


# a cloud said to stand on its support plane may dip below it by sensor noise, not by more than
# this share of its points deeper than SUPPORT_BELOW_M (a wrong sign of the normal puts about
# half of them there)
SUPPORT_BELOW_M = 0.005
SUPPORT_BELOW_SHARE = 0.1
SUPPORT_LIFT_CLEARANCE_M = 0.002  # a candidate reaching below the table starts this far above it


def _check_above(points: np.ndarray, support) -> None:
    below = support.signed_distance(points) < -SUPPORT_BELOW_M
    if below.mean() > SUPPORT_BELOW_SHARE:
        raise InvalidConfig(f"{100 * below.mean():.0f} % of the cloud's points lie more than {1000 * SUPPORT_BELOW_M:g} mm below the "
                            f"support plane {np.round(support.coefficients, 4).tolist()}: the plane lies too high, or its normal "
                            "(a, b, c) points into the table (it must point from the table toward the object, in the cloud's frame)")


def above_support(points: np.ndarray, support) -> np.ndarray:
    """The points on the free side of ``support`` (a SupportPlane), or all of them when fewer
    than 3 are there (the cloud's own check then speaks)."""
    keep = support.signed_distance(points) >= 0
    return points[keep] if keep.sum() >= 3 else points


def _choice(name: str, value, choices) -> None:
    if value not in choices:
        raise InvalidConfig(f"{name} must be one of {', '.join(repr(c) for c in choices)}; got {value!r}")


def _points(cloud, seed: int) -> np.ndarray:
    if isinstance(cloud, (str, pathlib.Path)):
        from optigrasp.cloud_io import read_cloud

        return read_cloud(cloud, seed=seed)
    if isinstance(cloud, PointCloud):
        return cloud.points
    return cloud


def _angle_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return np.degrees(2 * np.arccos(np.clip(np.abs(qb @ qa), 0.0, 1.0)))


def _duplicates(pos: np.ndarray, quat: np.ndarray, others_pos: np.ndarray, others_quat: np.ndarray, config: PlanConfig) -> bool:
    """Whether a wrist at ``pos``, ``quat`` lies within both duplicate limits of one of the others."""
    if not len(others_pos):
        return False
    close = np.linalg.norm(others_pos - pos, axis=1) <= config.duplicate_m
    return bool((close & (_angle_deg(quat, others_quat) <= config.duplicate_deg)).any())


def _add_distinct(wrists: tuple[list, list], pos: np.ndarray, quat: np.ndarray, config: PlanConfig) -> None:
    """Append a wrist to ``wrists`` (positions, quaternions) unless one of them duplicates it."""
    if not _duplicates(pos, quat, np.reshape(wrists[0], (-1, 3)), np.reshape(wrists[1], (-1, 4)), config):
        wrists[0].append(pos)
        wrists[1].append(quat)


def _distinct(order, grasps, config: PlanConfig) -> list[int]:
    """The grasps of ``order`` that no earlier one of them duplicates, in order."""
    kept: list[int] = []
    for i in order:
        if not _duplicates(grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.wrist_pos[kept], grasps.wrist_quat[kept], config):
            kept.append(int(i))
    return kept


def carve_view(pts: np.ndarray, observed: np.ndarray, tolerance_m: float) -> np.ndarray:
    """The points ``pts`` of a completed view (camera frame, z away from the camera) that the
    camera's view allows: those whose (x, y) lies within ``tolerance_m`` of an ``observed`` point's
    and that lie no more than ``tolerance_m`` in front of (at smaller z than) that nearest observed
    point. What lies beside the view's outline or before its surface would have been seen."""
    from scipy.spatial import cKDTree

    gap, nearest = cKDTree(observed[:, :2]).query(pts[:, :2])
    keep = (gap <= tolerance_m) & (pts[:, 2] >= observed[nearest, 2] - tolerance_m)
    return pts[keep]


def scale_hidden_depth(pts: np.ndarray, observed: np.ndarray, scale: float) -> np.ndarray:
    """The points ``pts`` of a completed view (camera frame, z away from the camera) with their
    depth behind the seen surface scaled by ``scale``: a point farther along z than the
    ``observed`` point nearest it across the view (in x, y) moves along z to that point's depth
    plus ``scale`` × its depth behind it. How deep an object reaches behind what the camera saw
    is what one view tells least."""
    from scipy.spatial import cKDTree

    near_z = observed[cKDTree(observed[:, :2]).query(pts[:, :2])[1], 2]
    behind = pts[:, 2] > near_z
    out = pts.copy()
    out[behind, 2] = near_z[behind] + scale * (pts[behind, 2] - near_z[behind])
    return out


def _carved_and_widened(completed: np.ndarray, observed: np.ndarray, config: "PlanConfig", depth_scale: float = 1.0) -> np.ndarray:
    """A completed view as the planner plans on it: carved (``completion_carve_m``), its depth
    behind the view scaled by ``depth_scale`` (1: as guessed), then moved out where the view did
    not see (``completion_margin_m``; normals only: the geometry is built once, from the widened
    points)."""
    from optigrasp.geometry import cloud_normals

    if config.completion_carve_m > 0:
        completed = carve_view(completed, observed, config.completion_carve_m)
    if depth_scale != 1.0:
        completed = scale_hidden_depth(completed, observed, depth_scale)
    if config.completion_margin_m > 0:
        completed = widen_uncertain(*cloud_normals(completed, config=config.cloud_geometry_config()), observed, config.completion_margin_m, config.completion_margin_reach_m)
    return completed


def widen_uncertain(pts: np.ndarray, normals: np.ndarray, observed: np.ndarray, margin_m: float, reach_m: float) -> np.ndarray:
    """The points ``pts`` of a completed view, each moved out along its outward unit normal by
    ``margin_m`` × min(1, distance to the nearest ``observed`` point / ``reach_m``)."""
    from scipy.spatial import cKDTree

    share = np.minimum(1.0, cKDTree(observed).query(pts)[0] / reach_m)
    return pts + (margin_m * share)[:, None] * normals


_STAGES: dict = {}  # what forked workers inherit: the plan's _Stages


def _stage_worker(grasp):
    return _STAGES["stages"].run(grasp)


class _Stages:
    """The NLP (``nlp``, a Refiner, or None) and verification (``judge``, a Judge, or None) of
    candidates, one at a time, in order: refined, then replayed if the refinement calls it ok.

    With ``workers`` > 1 a pool of forked processes (one for the whole plan) takes the next
    candidates while the caller reads the results in order; :meth:`results` yields them as
    :meth:`run` would here, so the caller stops at the same candidate and the plan does not
    depend on ``workers`` (candidates started beyond it are dropped). ``refine()`` and
    ``verdicts()`` fork a pool per call and split a chunk evenly; per chunk and stage that cost
    most of what the second core gave.
    """

    def __init__(self, hand, nlp, judge, label: str, workers: int, min_clearance_m: float = 0.0, also=(), reopen_rad: float = 0.0,
                 reopen_clearance_m: float = 0.0, support=None, support_epsilon_m: float = 0.001, defer_residual: float | None = None):
        self.hand, self.nlp, self.judge, self.label, self.workers = hand, nlp, judge, label, int(workers)
        # a refined grasp whose grip residual is at or above this is not replayed in turn: it
        # cannot count toward num_grasps, and is verified (:meth:`verify`) only if needed
        self.defer_residual = defer_residual
        self.support, self.support_epsilon_m = support, float(support_epsilon_m)
        self.also = list(also)  # Judges on other geometries a verified grasp must also hold on
        self.min_clearance_m = float(min_clearance_m)
        self.reopen_rad, self.reopen_clearance_m = float(reopen_rad), float(reopen_clearance_m)
        self._pool = None

    def run(self, grasp):
        """(grasp, refinement status, grip residual, IPOPT iterations, passed, shown status,
        refinement seconds, verification seconds, deferred) of a one-grasp set, in this process;
        ``deferred``: replayable but not replayed (``defer_residual``)."""
        t0 = time.perf_counter()
        if self.nlp is not None:
            result = self.nlp(grasp)
            grasp, status, grip, its = result.grasps, str(result.status[0]), float(result.grip_residual[0]), int(result.inner_iterations[0])
            if status == "ok" and self.min_clearance_m > 0:
                t, q, th = grasp.wrist_pos[0], grasp.wrist_quat[0], grasp.joints[0]
                if self.nlp.linearizer.min_distance(t, q, th, cutoff=self.min_clearance_m, support=False) < self.min_clearance_m:
                    opened = (self.nlp.open_to_clearance(t, q, th, self.min_clearance_m, self.reopen_clearance_m, self.reopen_rad)
                              if self.reopen_rad > 0 else None)
                    if opened is None:
                        status = "too_close"
                    else:
                        grasp = dataclasses.replace(grasp, joints=opened[None])
        else:
            status, grip, its = self.label, float("nan"), None
        if self.support is not None and status in ("ok", "learned", "unrefined"):
            if self.support.motion_clearance(self.hand, grasp)[0] < -self.support_epsilon_m:
                status = "below_support"
        t1 = time.perf_counter()
        passed, shown, deferred = False, status, False
        # only grasps the refinement calls ok are replayed: the others (penetrating, in touch with
        # nothing, unsolved) rank below every ok grasp whatever the judge would say
        if self.judge is not None and status in ("ok", "learned", "unrefined"):
            if self.defer_residual is not None and grip >= self.defer_residual:  # NaN is not deferred
                deferred = True
            else:
                passed, shown = self.verify(grasp)
        return grasp, status, grip, its, passed, shown, t1 - t0, time.perf_counter() - t1, deferred

    def verify(self, grasp) -> tuple[bool, str]:
        """(passed, shown status) of a refined one-grasp set: replayed on the geometry, then on
        each of ``also``."""
        row = self.judge.rows(grasp, metrics=False)[0]
        passed, shown = bool(row["success"]), "verified" if row["success"] else f"failed_{row['failure']}"
        for other in self.also if passed else ():
            row = other.rows(grasp, metrics=False)[0]
            if not row["success"]:
                return False, f"failed_{row['failure']}_elsewhere"
        return passed, shown

    def results(self, next_grasp):
        """The results of :meth:`run` on the one-grasp sets ``next_grasp()`` gives (None: no
        more), in order, while the caller asks for them."""
        from optigrasp.checks import check_grasps

        if self.workers <= 1:
            while (grasp := next_grasp()) is not None:
                check_grasps(self.hand, grasp)
                yield self.run(grasp)
            return
        import collections
        import multiprocessing

        from optigrasp.checks import worker_ignores_interrupt

        if self._pool is None:
            _STAGES["stages"] = self
            self._pool = multiprocessing.get_context("fork").Pool(self.workers, initializer=worker_ignores_interrupt)
        started, more = collections.deque(), True
        while True:
            # two per worker under way, so that none waits while the caller reads
            while more and len(started) < 2 * self.workers:
                grasp = next_grasp()
                if grasp is None:
                    more = False
                    break
                check_grasps(self.hand, grasp)
                started.append(self._pool.apply_async(_stage_worker, (grasp,)))
            if not started:
                return
            yield started.popleft().get()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
        _STAGES.clear()


@dataclasses.dataclass(frozen=True)
class PlanningCloud:
    """What a plan is made on (:func:`planning_cloud`): the stages before the prior."""

    points: np.ndarray  # the input cloud, validated, its stray points dropped
    stray_points_dropped: int
    view: dict  # asked, decided, camera_view_score, completed, completion
    guessed: np.ndarray  # a completed view as the completion gave it; else ``points``
    planned_on: np.ndarray  # the points the prior samples on (a completion carved and widened)
    geometry: object  # the ObjectGeometry refined and verified on
    seconds: dict  # per stage: input, view, completion, geometry
    arguments: dict = dataclasses.field(default_factory=dict)  # view, completion, seed, config, support_plane as given


def planning_cloud(cloud, *, view: str = "auto", completion: str = "learned", seed: int = 0, config: PlanConfig | None = None,
                   progress=None, support_plane=None) -> PlanningCloud:
    """The input, view, completion and geometry stages of :func:`plan_grasp` (its arguments of
    the same names): what the grasps are planned on, e.g. to draw them on it."""
    config = config or PlanConfig()
    _choice("view", view, VIEWS)
    _choice("completion", completion, COMPLETIONS)
    from optigrasp.support import support_plane_of

    support = support_plane_of(support_plane)
    say = progress or (lambda line: None)
    seconds: dict[str, float] = {}

    def lap(stage: str, t0: float) -> None:
        seconds[stage] = seconds.get(stage, 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    points = PointCloud(_points(cloud, seed)).points
    n_stray = 0
    if config.stray_spacing_factor > 0:
        from optigrasp.cloud import stray_points

        stray = stray_points(points, config.stray_spacing_factor)
        n_stray = int(stray.sum())
        if n_stray:
            try:
                points = PointCloud(points[~stray]).points
            except InvalidPointCloud as e:
                raise InvalidPointCloud(f"{e}, after {n_stray} stray points were dropped "
                                        "(PlanConfig(stray_spacing_factor=0) keeps every point)") from None
            say(f"input: {n_stray} stray points dropped")
    if support is not None:
        _check_above(points, support)
    lap("input", t0)

    t0 = time.perf_counter()
    from optigrasp.views import SINGLE_VIEW_THRESHOLD, camera_view_score

    score = camera_view_score(points)
    single = score >= SINGLE_VIEW_THRESHOLD
    decided = view if view != "auto" else ("partial" if single else "complete")
    completed = decided == "partial" and completion != "none"
    view_info = {"asked": view, "decided": decided, "camera_view_score": score, "completed": completed,
                 "completion": completion if decided == "partial" else None}
    lap("view", t0)
    say(f"view: {decided} ({100 * score:.0f} % visible from the camera's side)")

    t0 = time.perf_counter()
    guessed = points  # the completion as the network or the method gave it
    if completed:
        from optigrasp.prior.completion import complete_view, load_completion

        completion_model = load_completion(config.completion_checkpoint) if completion == "learned" else None
        guessed = complete_view(points, completion, seed=seed, model=completion_model)
        say(f"completion: {len(points)} view points + {len(guessed) - len(points)} completed ({completion})")
    lap("completion", t0)

    t0 = time.perf_counter()
    from optigrasp.geometry import ObjectGeometry

    planned_on = _carved_and_widened(guessed, points, config) if completed else points
    if support is not None:  # the object does not reach through its table
        guessed, planned_on = above_support(guessed, support), above_support(planned_on, support)
    solid = planned_on  # the points the geometry is built from
    if config.surface_offset_m > 0 and not completed:
        from optigrasp.geometry import cloud_normals

        solid_pts, solid_normals = cloud_normals(planned_on, config=config.cloud_geometry_config())
        solid = solid_pts + config.surface_offset_m * solid_normals
    geometry = ObjectGeometry.from_cloud(solid, config=config.cloud_geometry_config()).with_support(support)
    lap("geometry", t0)
    say(f"geometry: {len(geometry.pieces)} convex pieces")
    arguments = {"view": view, "completion": completion, "seed": seed, "config": config, "support_plane": support}
    return PlanningCloud(points, n_stray, view_info, guessed, planned_on, geometry, seconds, arguments)


def _reuse(made: PlanningCloud, view: str, completion: str, config, support_plane) -> PlanConfig:
    """The PlanConfig to plan ``made`` with: its own. Arguments of :func:`plan_grasp` that decide
    the stages before the prior must be left out or equal the ones ``made`` was made with."""
    from optigrasp.support import support_plane_of

    asked = made.arguments
    if not asked:
        raise InvalidConfig("a PlanningCloud to plan on comes from planning_cloud()")
    given = {"view": (view, "auto"), "completion": (completion, "learned")}
    for name, (value, default) in given.items():
        if value != default and value != asked[name]:
            raise InvalidConfig(f"{name}={value!r}: the PlanningCloud was made with {name}={asked[name]!r} (leave it out, or make it again)")
    if config is not None and config != asked["config"]:
        raise InvalidConfig("config differs from the one the PlanningCloud was made with (leave it out, or make it again)")
    plane = support_plane_of(support_plane)
    if plane is not None and (asked["support_plane"] is None or not np.allclose(plane.coefficients, asked["support_plane"].coefficients)):
        raise InvalidConfig("support_plane differs from the one the PlanningCloud was made with (leave it out, or make it again)")
    return asked["config"]


def plan_grasp(cloud, *, hand="allegro", num_grasps: int = 8, view: str = "auto", completion: str = "learned", prior: str = "cvae",
               refine: str = "nlp", verify: str | None = "mujoco", seed: int = 0, time_budget_s: float | None = None, workers: int = 1,
               config: PlanConfig | None = None, progress=None, support_plane=None):
    """Grasps of ``hand`` for the object seen as ``cloud``, in the cloud's frame (a GraspSet).

    Args:
        cloud: (N, 3) points in metres, a :class:`PointCloud`, or a file (.npy, .ply, .pcd, .xyz;
            a mesh file gives surface samples); or a :class:`PlanningCloud` from
            :func:`planning_cloud`, planned on as it was made (``view``, ``completion``,
            ``config`` and ``support_plane`` left out or the same; ``seed`` seeds the stages after it).
        hand: a hand name or a HandModel.
        num_grasps: how many grasps to return (fewer if fewer distinct ones were found).
        view: ``auto`` (decide), ``partial`` (a single view, in its camera frame: z away from the
            camera), ``complete``.
        completion: how a single view is completed: ``learned``, ``extrude``, ``mirror``, ``none``.
        prior: ``cvae`` or ``sampling``.
        refine: ``nlp``, ``learned``, ``learned+nlp`` or ``none``.
        verify: ``mujoco`` or None.
        seed: the one source of randomness (prior samples, sampler, mesh-file samples).
        time_budget_s: start no new candidate after this many seconds (None: no limit).
        workers: processes for refinement and verification.
        config: :class:`PlanConfig`.
        progress: a callable taking one line of text per stage (e.g. ``print`` to stderr), or None.
        support_plane: the table under the object, ``(a, b, c, d)`` of ``a x + b y + c z + d = 0``
            in the cloud's frame with (a, b, c) toward the object (or a
            :class:`~optigrasp.support.SupportPlane`): the hand stays above it (the module
            docstring); None: no table.

    Raises:
        InvalidPointCloud, UnknownHand, InvalidConfig, InvalidCheckpoint (no prior, or no learned
        refinement, for the hand).
    """
    t_start = time.perf_counter()
    check_count("num_grasps", num_grasps)
    _choice("view", view, VIEWS)
    _choice("completion", completion, COMPLETIONS)
    reused = isinstance(cloud, PlanningCloud)
    config = _reuse(cloud, view, completion, config, support_plane) if reused else config or PlanConfig()
    _choice("prior", prior, PRIORS)
    _choice("refine", refine, REFINERS)
    _choice("verify", verify, ("mujoco", None))
    if time_budget_s is not None and not (isinstance(time_budget_s, (int, float)) and time_budget_s > 0):
        raise InvalidConfig(f"time_budget_s must be a positive number of seconds or None; got {time_budget_s!r}")
    check_workers(workers)
    say = progress or (lambda line: None)
    seconds: dict[str, float] = {}

    def lap(stage: str, t0: float) -> None:
        seconds[stage] = seconds.get(stage, 0.0) + time.perf_counter() - t0

    from optigrasp.hands import load_hand

    t0 = time.perf_counter()
    hand = load_hand(hand) if isinstance(hand, str) else hand
    lap("input", t0)
    if reused:  # its stages' seconds count as spent, toward the budget and the total
        made = cloud
        view, completion = made.arguments["view"], made.arguments["completion"]
        t_start -= sum(made.seconds.values())
    else:
        made = planning_cloud(cloud, view=view, completion=completion, seed=seed, config=config, progress=say, support_plane=support_plane)
    for stage, took in made.seconds.items():  # a reused PlanningCloud: the seconds it took then
        seconds[stage] = seconds.get(stage, 0.0) + took
    points, guessed, planned_on, geometry = made.points, made.guessed, made.planned_on, made.geometry
    support = geometry.support
    view_info, completed, n_stray = made.view, made.view["completed"], made.stray_points_dropped

    t0 = time.perf_counter()
    n_candidates = config.candidates * int(num_grasps)
    if prior == "cvae":
        from optigrasp.prior.sampler import GraspPrior, shipped_prior, shipped_support_prior

        model = shipped_prior(hand) if config.prior_checkpoint is None else GraspPrior.load(hand, config.prior_checkpoint)
        if support is not None and config.support_prior:  # a prior that knows the table, where there is one
            if config.support_prior_checkpoint is not None:
                model = GraspPrior.load(hand, config.support_prior_checkpoint)
                if not model.reads_support:
                    raise InvalidConfig(f"support_prior_checkpoint {config.support_prior_checkpoint}: a prior trained without a support plane")
            elif config.prior_checkpoint is None:
                model = shipped_support_prior(hand) or model

    rejected = [0]  # candidates dropped for reaching below the support plane

    def draw(round_: int):
        # round 0 draws with the seed itself, later rounds with seeds derived from it
        round_seed = int(seed) if round_ == 0 else int(np.random.SeedSequence([int(seed), round_]).generate_state(1)[0])
        screen = support is not None and config.support_reject_depth_m is not None
        if prior == "cvae":  # beside a table, more samples to keep those above it
            drawn = model.sample(planned_on, n_candidates * (config.support_oversample if screen else 1), seed=round_seed,
                                 support_plane=support if model.reads_support else None)
        else:
            from optigrasp.evaluation.datagen import sample_grasps

            drawn = sample_grasps(hand, geometry, n_candidates, config.sampling_attempts * int(num_grasps), seed=round_seed)[0]
        if screen and len(drawn):
            clear = support.grasp_clearances(hand, drawn)
            keep = np.flatnonzero(clear >= -config.support_reject_depth_m)[:n_candidates]  # in the order drawn
            rejected[0] += len(drawn) - len(keep)
            # a kept candidate that reaches below the table starts lifted clear of it along the
            # plane's normal (the NLP's proximity term then holds it there)
            drawn = support.lifted(drawn.subset(keep), clear[keep], SUPPORT_LIFT_CLEARANCE_M)
        return drawn

    candidates = draw(0)
    lap("prior", t0)
    say(f"prior: {len(candidates)} candidates ({prior})" + (f"; {rejected[0]} reaching below the support plane dropped" if rejected[0] else ""))

    from optigrasp.grasps import GraspSet

    if refine.startswith("learned"):
        from optigrasp.prior.refine_net import LearnedRefiner, shipped_refiner

        refiner = shipped_refiner(hand) if config.refine_checkpoint is None else LearnedRefiner.load(hand, config.refine_checkpoint)
    nlp = judge = used_fields = None
    also = []
    if refine.endswith("nlp"):
        from optigrasp.solvers.config import RefineConfig
        from optigrasp.solvers.refine import Refiner

        fields = dict(config.refine_fields)
        if verify == "mujoco" and config.count_residual is not None:
            # a grasp that ends at or above count_residual cannot count: retry it
            fields.setdefault("retry_residual", config.count_residual)
        if completed:
            fields["grasp_clearance_m"] = config.partial_clearance_m
            if verify == "mujoco":
                fields.update(config.partial_refine_fields)
        elif verify == "mujoco":
            fields.update(config.complete_refine_fields)
        nlp = Refiner(hand, geometry, RefineConfig.for_hand(hand, fields))
        used_fields = fields
    if verify == "mujoco":
        from optigrasp.evaluation.judge import Judge
        from optigrasp.rotations import rotvec_to_matrix

        judge = Judge(hand, geometry, config.verification_judge_config(partial=completed))
        if completed:  # other guesses at the hidden side a verified grasp must also hold on
            from optigrasp.geometry import ObjectGeometry
            from optigrasp.prior.completion import complete_view, load_completion

            t0 = time.perf_counter()
            others = [_carved_and_widened(guessed, points, config, depth_scale=f) for f in config.partial_verify_depth_scales]
            for roll in config.partial_verify_rolls_deg if completion == "learned" else ():
                R = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(roll)]))  # about the viewing axis, z
                network = load_completion(config.completion_checkpoint)  # loaded once per process
                others.append(_carved_and_widened(complete_view(points @ R.T, completion, seed=made.arguments["seed"], model=network) @ R, points, config))
            if support is not None:
                others = [above_support(o, support) for o in others]
            also = [Judge(hand, ObjectGeometry.from_cloud(o, config=config.cloud_geometry_config()), config.verification_judge_config(partial=True, other=True)) for o in others]
            lap("geometry", t0)
    stages = _Stages(hand, nlp, judge, "learned" if refine == "learned" else "unrefined", workers, config.min_clearance_m, also,
                     config.reopen_rad, config.reopen_clearance_m, support, nlp.config.epsilon_m if nlp is not None else 0.001,
                     defer_residual=config.count_residual)
    if refine.startswith("learned"):  # the learned steps run on all candidates at once (torch, batched)
        t0 = time.perf_counter()
        candidates = refiner.refine(geometry, candidates, steps=config.learned_steps)
        lap("refine", t0)
    seconds.update(refine=seconds.get("refine", 0.0), verify=0.0)
    state = {"candidates": candidates, "rounds": 0, "started": 0}

    def next_grasp():
        # the next candidate to start, or None: verification off and num_grasps started, the time
        # budget passed (after the first), or the candidates used up after extra_rounds more draws
        if verify != "mujoco" and state["started"] >= num_grasps:
            return None
        if time_budget_s is not None and state["started"] and time.perf_counter() - t_start > time_budget_s:
            return None
        while state["started"] >= len(state["candidates"]):
            if verify != "mujoco" or state["rounds"] >= (config.extra_rounds if support is None else config.support_extra_rounds):
                return None
            state["rounds"] += 1
            t0 = time.perf_counter()
            more = draw(state["rounds"])
            lap("prior", t0)
            if refine.startswith("learned") and len(more):
                t0 = time.perf_counter()
                more = refiner.refine(geometry, more, steps=config.learned_steps)
                lap("refine", t0)
            if len(more):
                state["candidates"] = GraspSet.concatenate([state["candidates"], more], meta=state["candidates"].meta)
                say(f"prior: {len(more)} more candidates (round {state['rounds'] + 1})")
        state["started"] += 1
        return state["candidates"].subset([state["started"] - 1])

    parts, rows, iterations = [], {"status": [], "grip": [], "passed": [], "held_planned": [], "refined_ok": []}, []
    worker_seconds = [0.0, 0.0]
    # the distinct verified grasps' wrists, and those of the ones that count toward num_grasps
    # (PlanConfig.count_residual), as (positions, quaternions)
    verified_wrists, counted_wrists = ([], []), ([], [])
    waiting = []  # the candidates whose replay was deferred (_Stages.defer_residual), by index
    t_loop, outside = time.perf_counter(), seconds["prior"] + seconds["refine"]
    try:
        for grasp, status, grip, its, passed, shown, s_refine, s_verify, deferred in stages.results(next_grasp):
            if deferred:
                waiting.append(len(parts))
            parts.append(grasp)
            rows["status"].append(shown)
            rows["grip"].append(grip)
            rows["passed"].append(passed)
            rows["held_planned"].append(passed or shown.endswith("_elsewhere"))
            rows["refined_ok"].append(status == "ok")
            if its is not None:
                iterations.append(its)
            worker_seconds[0] += s_refine
            worker_seconds[1] += s_verify
            pos, quat = grasp.wrist_pos[0], grasp.wrist_quat[0]
            if passed:
                _add_distinct(verified_wrists, pos, quat, config)
                if config.count_residual is None or not grip >= config.count_residual:  # NaN (no residual) counts
                    _add_distinct(counted_wrists, pos, quat, config)
            verified = len(verified_wrists[0])
            say(f"candidate {len(parts)}: {shown} ({verified} distinct verified)")
            if verify == "mujoco" and len(counted_wrists[0]) >= num_grasps:
                break
    finally:
        stages.close()
    # the loop's wall time (less the draws and learned steps in it), split between the two stages
    # by the time each took in the workers
    wall = time.perf_counter() - t_loop - (seconds["prior"] + seconds["refine"] - outside)
    share = worker_seconds[0] / max(1e-12, sum(worker_seconds))
    seconds["refine"] += wall * share
    seconds["verify"] += wall * (1 - share)
    # too few counted: the deferred candidates are replayed, best grip first, until num_grasps
    # distinct ones are verified (they rank after the counted ones, as if replayed in turn)
    t0, replayed = time.perf_counter(), 0
    for i in sorted(waiting, key=lambda i: rows["grip"][i]) if len(counted_wrists[0]) < num_grasps else ():
        if len(verified_wrists[0]) >= num_grasps or (time_budget_s is not None and time.perf_counter() - t_start > time_budget_s):
            break
        passed, shown = stages.verify(parts[i])
        replayed += 1
        rows["passed"][i], rows["status"][i], rows["held_planned"][i] = passed, shown, passed or shown.endswith("_elsewhere")
        if passed:
            _add_distinct(verified_wrists, parts[i].wrist_pos[0], parts[i].wrist_quat[0], config)
    seconds["verify"] += time.perf_counter() - t0
    candidates, rounds, done, verified = state["candidates"], state["rounds"], len(parts), len(verified_wrists[0])
    all_grasps = GraspSet.concatenate(parts, meta={}) if parts else None

    t0 = time.perf_counter()
    if all_grasps is not None:  # every candidate's refined grasp, in order
        grip = np.array(rows["grip"])
        key_grip = np.where(np.isfinite(grip), grip, np.inf)
        order = np.lexsort((key_grip, ~np.array(rows["refined_ok"]), ~np.array(rows["held_planned"]), ~np.array(rows["passed"])))
        keep = _distinct(order, all_grasps, config)[: int(num_grasps)]
        status = np.array(rows["status"], dtype=str)[keep] if keep else np.zeros(0, dtype=str)
        out = all_grasps.subset(np.array(keep, dtype=int))
        out = dataclasses.replace(out, score=-grip[keep], status=status)
    else:  # the prior gave nothing (the sampler may accept no attempt)
        out = candidates
    lap("rank", t0)
    from optigrasp.provenance import provenance

    total = time.perf_counter() - t_start
    meta = {
        "producer": "plan_grasp", "hand": hand.name, "seed": int(seed), "num_grasps": int(num_grasps),
        "prior": prior, "refine": refine, "completion": view_info["completion"], "verify": verify, "workers": int(workers), "time_budget_s": time_budget_s,
        "view": view_info, "config": dataclasses.asdict(config), "refine_fields": used_fields, "seconds": {**seconds, "total": total},
        "candidates": int(len(candidates)), "prior_rounds": rounds + 1, "candidates_processed": int(done), "verified_distinct": int(verified),
        "replays_deferred": len(waiting), "deferred_replayed": replayed,
        "ipopt_iterations_mean": float(np.mean(iterations)) if iterations else None,
        "cloud_points": int(len(points)), "stray_points_dropped": n_stray, "provenance": provenance(),
        "support_plane": support.coefficients.tolist() if support is not None else None, "support_rejected": rejected[0],
        "support_prior": bool(prior == "cvae" and support is not None and model.reads_support),
    }
    say(f"returned {len(out)} grasps in {total:.2f} s")
    return dataclasses.replace(out, meta=meta)
