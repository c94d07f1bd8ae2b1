"""What the console shows, as pure functions of what the loop port says: no threads, no browser, no loop.

:func:`compose` turns the loop's snapshot, its last committed record, this step's posterior at the
incision gate (when it came) and what is drawn around the map into the live :class:`ConsoleView`, status
text included; :func:`stored_view` does the same for a stored step (step-through). Every glyph of the live
view belongs to the state now: the pending proposal at a gate, the retraction being carried out, else the
proposal the step starts from (after an E-STOP, a pause or a fault; none once the run is over); the
incision candidates only at the incision and cut gates. What happened without the operator (an incision
skipped for want of candidates, steps that cut nothing: :class:`Progress`) is said on the status line. Step numbering: a view
of step t while step t runs shows step t - 1's map and metrics (the map the step was decided on) and says
so in ``metrics_step``, which is where the metrics plot puts them; a replay puts record t at t too.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from bro_console.loop.array_types import Floats, Indices
from bro_console.camera.frames import CameraPose
from bro_console.console.exposure_note import exposure_note
from bro_console.console.from_record import view_from_record
from bro_console.console.rules import STALL_STEPS
from bro_console.console.wording import counted, state_words
from bro_console.console.view_state import (ACQUISITION, OCCLUSION, POSTERIOR_MEAN, POSTERIOR_STD, ArmLinkMesh,
                                            ConsoleView)
from bro_console.loop.events import Observed, PosteriorReady
from bro_console.core.retraction import RetractionPlane
from bro_console.loop.gates import NO_CANDIDATES, CutRequest, IncisionProposal, RetractionProposal
from bro_console.loop.port import PortSession
from bro_console.loop.shared_state import LoopSnapshot
from bro_console.records import StepRecord


@dataclass(frozen=True, eq=False)
class DecisionMap:
    """This step's map at its incision gate: the posterior after the update with this step's observation.

    Attributes:
        step: the step it belongs to.
        layers: POSTERIOR_MEAN, POSTERIOR_STD and OCCLUSION, (N,) each.
        cloud: (n, 3) this step's observed cloud, metres, scene frame.
    """

    step: int
    layers: dict[str, Floats]
    cloud: Floats

    @classmethod
    def of(cls, posterior: PosteriorReady, observed: Observed) -> "DecisionMap":
        """From the loop's posterior event and the observation it was computed from."""
        visible = np.asarray(posterior.visible, dtype=bool)
        return cls(posterior.step, {POSTERIOR_MEAN: np.asarray(posterior.mu),
                                    POSTERIOR_STD: np.sqrt(np.maximum(np.asarray(posterior.cov_diag), 0.0)),
                                    OCCLUSION: (~visible).astype(np.float64)}, np.asarray(observed.cloud))


@dataclass(frozen=True)
class Progress:
    """How the dissection is going, as the console counts it from the committed steps.

    Attributes:
        idle_steps: consecutive committed steps, up to the last, that cut nothing.
        limit: after this many the console says the dissection is not progressing.
    """

    idle_steps: int = 0
    limit: int = STALL_STEPS

    def after(self, record: StepRecord) -> "Progress":
        """The count once ``record`` is committed: reset by a step that cut something, else one more."""
        cut = record.executed_incision is not None and len(record.executed_incision) > 0
        return replace(self, idle_steps=0 if cut else self.idle_steps + 1)

    @property
    def stalled(self) -> bool:
        """The dissection is not progressing (``limit`` steps or more cut nothing)."""
        return self.idle_steps >= self.limit


@dataclass(frozen=True, eq=False)
class Surroundings:
    """What is drawn around the map (read from the port just before composing).

    Attributes:
        tissue_vertices, tissue_faces: the tissue surface, (V, 3) metres and (F, 3).
        cut_discs: centres (D, 3) and radii (D,) of the discs cut so far, or None (unknown: a real robot).
        arm_links: the arm at its measured joints (empty: none drawn).
        camera: the depth camera.
        warning: a sentence shown above the status (the registration no longer holds), or None.
    """

    tissue_vertices: Floats
    tissue_faces: Indices
    cut_discs: tuple[Floats, Floats] | None
    arm_links: tuple[ArmLinkMesh, ...]
    camera: CameraPose
    warning: str | None = None


def record_view(record: StepRecord, session: PortSession, around: Surroundings, *, latest_step: int,
                acquisition: str, status: str) -> ConsoleView:
    """``record`` drawn in ``around``: its map, cloud, executed retraction and incision candidates."""
    centres, radii = (None, None) if around.cut_discs is None else around.cut_discs
    return view_from_record(
        record, query_points=session.query_points, tissue_vertices=around.tissue_vertices,
        tissue_faces=around.tissue_faces, acquisition=record.acquisition or acquisition, ground_truth=record.truth,
        latest_step=max(latest_step, record.index), cut_disc_centres=centres, cut_disc_radii=radii,
        arm_links=around.arm_links, camera=around.camera, status=status)


def _prior_view(snapshot: LoopSnapshot, session: PortSession, around: Surroundings, status: str) -> ConsoleView:
    """The view before the first step: the prior map (exact moments: no Monte-Carlo texture on a blank map)."""
    q = session.query_points
    layers = {POSTERIOR_MEAN: session.prior_mean, POSTERIOR_STD: session.prior_std, ACQUISITION: np.zeros(len(q))}
    view = ConsoleView(step=0, tissue_vertices=around.tissue_vertices, tissue_faces=around.tissue_faces,
                       query_points=q, layers=layers, arm_links=around.arm_links, camera=around.camera,
                       status=status, prior=True)
    p = session.first_retraction
    if p is None:
        return view
    return replace(view, acquisition_index=p.q_star_index, retraction_plane=p.plane.as_tuple(),
                   lifted_mask=p.lifted_mask)


def _at_decision_time(view: ConsoleView, decision_map: DecisionMap | None, step: int) -> ConsoleView:
    """``view`` with this step's posterior and cloud, once the loop has updated the map with them. That map
    is no record's yet: its metrics come with the record, at the commit."""
    if decision_map is None or decision_map.step != step:
        return view
    return replace(view, layers={**view.layers, **decision_map.layers}, cloud_points=decision_map.cloud,
                   cloud_colors=None, prior=False, metrics_step=None, auprc=None, discs_left=None)


def compose(snapshot: LoopSnapshot, session: PortSession, last: StepRecord | None,
            decision_map: DecisionMap | None, around: Surroundings, fault: str | None = None,
            progress: Progress | None = None) -> ConsoleView:
    """The live view: the last committed step's map with the pending proposal (or the retraction being
    carried out, or the proposal the step starts from), the loop's run state and the status text.

    Args:
        snapshot: the loop now.  session: what stays fixed.  last: the last committed record, or None.
        decision_map: this step's posterior at its incision gate (shown there), or None.
        around: what is drawn around the map.  fault: why the last step was not completed, or None.
        progress: how many steps in a row cut nothing (None: not counted).
    """
    step, proposal = snapshot.step_index, snapshot.proposal
    status = status_text(snapshot, session, last, around, fault)
    if last is None:
        view = _prior_view(snapshot, session, around, status)
    else:
        view = record_view(last, session, around, latest_step=step, acquisition=snapshot.acquisition,
                           status=status)
    # The live step is the one in progress: its map is the last committed step's posterior.
    view = replace(view, step=step, latest_step=step, mode=snapshot.mode, acquisition_function=snapshot.acquisition,
                   paused=snapshot.paused, emergency_stopped=snapshot.emergency_stopped, finished=snapshot.finished,
                   pending_gate=None, proposal_id=None if snapshot.gate is None else (snapshot.gate_id, snapshot.revision),
                   overridden=snapshot.gate is not None and proposal is not snapshot.planned,
                   incision_candidates=np.zeros(0, np.int64))
    if proposal is None and snapshot.executing is None and last is not None:
        view = _starting_proposal(view, last, snapshot.finished)
    if isinstance(proposal, RetractionProposal):
        view = replace(view, acquisition_index=proposal.q_star_index, retraction_plane=proposal.plane.as_tuple(),
                       lifted_mask=proposal.lifted_mask, pending_gate="retraction")
    elif isinstance(proposal, (IncisionProposal, CutRequest)):  # the cut gate: the operator cuts by hand
        view = replace(_at_decision_time(view, decision_map, step), incision_candidates=proposal.indices,
                       pending_gate="incision" if isinstance(proposal, IncisionProposal) else "cut")
    view = _with_exposure_note(view, snapshot, session, last)
    if snapshot.executing is not None:  # from approval to release (incision gate included): the executed plan
        executing = snapshot.executing
        view = replace(view, acquisition_index=executing.q_star_index, executing=proposal is None,
                       retraction_plane=executing.plane.as_tuple(), lifted_mask=executing.lifted_mask)
    happened = what_happened(snapshot, last, progress)
    return replace(view, status=f"{view.status}  \n{happened}") if happened else view


def _starting_proposal(view: ConsoleView, last: StepRecord, finished: bool) -> ConsoleView:
    """``view`` with no gate open and nothing executing: q* and the plane of the proposal the step in progress
    starts from (the last record's next proposal: what an E-STOP, a pause or a fault returns to), or none
    once the run is over, instead of the last step's executed retraction."""
    q_star, plane = last.proposal.acquisition_index, last.proposal.plane
    if finished or q_star is None or plane is None:
        return replace(view, acquisition_index=None, retraction_plane=None, lifted_mask=None, grasp_point=None)
    retraction = RetractionPlane.from_coefficients(*(float(v) for v in plane))
    return replace(view, acquisition_index=int(q_star), retraction_plane=retraction.as_tuple(),
                   lifted_mask=retraction.lifted(view.query_points))


def what_happened(snapshot: LoopSnapshot, last: StepRecord | None, progress: Progress | None) -> str:
    """What the loop did without the operator that the screen must say: the last step's incision skipped for
    want of candidates (until this step's own incision gate), and (``progress``) steps in a row that cut
    nothing, with what the surgeon can do; "" when there is nothing to say (or the run is over or stopped)."""
    if last is None or snapshot.finished or snapshot.emergency_stopped:
        return ""
    lines = []
    if snapshot.gate not in ("incision", "cut") and any(d.gate == "incision" and d.operator == NO_CANDIDATES
                                                       for d in last.decisions):  # until this step's own incision
        lines.append(f"Step {last.index} found no incision candidates: its incision was skipped automatically "
                     "(nothing was cut).")
    if progress is not None and progress.stalled:
        lines.append(f"**The dissection is not progressing:** {progress.idle_steps} steps in a row cut nothing. "
                     "You can move q* (Clicking the tissue: moves q*), type another plane, or Stop session.")
    return "  \n".join(lines)


def _with_exposure_note(view: ConsoleView, snapshot: LoopSnapshot, session: PortSession,
                        last: StepRecord | None) -> ConsoleView:
    """Say so, on the status line and with the proposal, when the last retraction did not expose q*: about the
    proposal on screen (the gate's, overrides included), else the one the last step stored."""
    proposal = snapshot.proposal
    if isinstance(proposal, RetractionProposal):
        q_star, plane = proposal.q_star_index, proposal.plane.as_tuple()
    elif last is not None and last.proposal.acquisition_index is not None and last.proposal.plane is not None:
        a, b, c = (float(v) for v in last.proposal.plane)
        q_star, plane = last.proposal.acquisition_index, (a, b, c)
    else:
        q_star, plane = None, None
    note = exposure_note(last, session.query_points, q_star, plane, session.tissue_centre, session.exposure)
    return replace(view, exposure_note=note, status=f"{view.status}; {note}" if note else view.status)


def stored_view(record: StepRecord, session: PortSession, around: Surroundings, *, live_step: int,
                acquisition: str) -> ConsoleView:
    """A stored step for step-through (nothing is re-run): its map and cloud on the tissue at rest, no arm."""
    status = f"showing stored step {record.index} (nothing re-run); step {live_step} is live"
    return replace(record_view(record, session, around, latest_step=live_step, acquisition=acquisition,
                               status=status), arm_links=())


def status_text(snapshot: LoopSnapshot, session: PortSession, last: StepRecord | None, around: Surroundings,
                fault: str | None) -> str:
    """The status line every viewer reads (the registration's warning, in bold, above it)."""
    status = _run_status(snapshot, session, last, around, fault)
    return status if around.warning is None else f"**{around.warning}**  \n{status}"


def _run_status(snapshot: LoopSnapshot, session: PortSession, last: StepRecord | None, around: Surroundings,
                fault: str | None) -> str:
    step = snapshot.step_index
    if snapshot.emergency_stopped:
        return f"step {step}: EMERGENCY STOP - the arm is halted"
    if snapshot.finished:
        return summary_text(step, session, last, around)
    if snapshot.paused and snapshot.gate is not None:
        return f"step {step}: paused at the {snapshot.gate} proposal; nothing moves until Resume"
    if isinstance(snapshot.proposal, CutRequest):
        return (f"step {step}: cut at the {len(snapshot.proposal.indices)} pink points by hand, then Approve "
                "(Skip if they were not cut)")
    if snapshot.gate is not None:
        return f"step {step}: {snapshot.gate} proposed, waiting for the operator's approval"
    if fault is not None:
        return f"step {step}: not completed ({fault}); nothing was recorded. Resume to try again"
    if snapshot.paused:
        return f"step {step}: paused"
    return f"step {step}: {state_words(snapshot.state)}"


def finish_reason(steps: int, session: PortSession, last: StepRecord | None) -> str:
    """Why a run that ended after ``steps`` steps ended, in words."""
    if last is not None and last.metrics.discs_left == 0:
        return "every attachment disc was cut"
    if session.max_steps <= steps:
        return f"the {session.max_steps}-step limit was reached"
    return "the operator stopped the session"


def summary_text(steps: int, session: PortSession, last: StepRecord | None, around: Surroundings) -> str:
    """What the dissection achieved, for the end of the run."""
    left = None if last is None else last.metrics.discs_left
    cut = None if around.cut_discs is None else len(around.cut_discs[1])
    discs = "" if left is None else f"; discs cut {cut}, still attached {left}"
    return f"finished after {counted(steps, 'step')} ({finish_reason(steps, session, last)}){discs}"
