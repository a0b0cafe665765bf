"""The search's bookkeeping of candidates that passed the tests but were not accepted (`search.supersede`)."""

from torsion_jax.diagnosis.search import N_SHORTLIST, Finding, supersede


def _finding(cause, location, step, significant):
    return Finding(cause=cause, location=location, gain_db=0.2, statistic=100.0, threshold=14.0, n_params=1,
                   significant=significant, parameters={}, evidence="held-out test", step=step)


def _search_state():
    """Step 1 measured a stiffness error (accepted) and a bearing (significant too, weaker); step 2 measured others."""
    acc = _finding("parameter_error", "stiffness.rotorshaft", 1, True)
    bearing = _finding("bearing_compliance", "mesh1", 1, True)
    weak = _finding("parameter_error", "damping.mesh1", 1, False)
    latest = {(f.cause, f.location): f for f in (acc, bearing, weak)}
    return latest, {1: acc}, acc, bearing, weak


def test_a_significant_candidate_explained_away_is_marked_superseded():
    latest, accepted_at, acc, bearing, weak = _search_state()
    screened = {1: {k: True for k in latest}, 2: {("bearing_compliance", "mesh1"): False,
                                                 ("parameter_error", "damping.mesh1"): True}}
    shortlisted = {1: set(latest), 2: {("parameter_error", "damping.mesh1")}}
    supersede(latest, accepted_at, screened, shortlisted, last_step=2)
    assert bearing.superseded_by == "parameter_error stiffness.rotorshaft"
    assert "no longer lowered the likelihood" in bearing.evidence and "not a cause found" in bearing.evidence
    assert bearing.as_json()["superseded_by"] == "parameter_error stiffness.rotorshaft"
    # the accepted finding and a rejected one are left as they are
    assert acc.superseded_by is None and weak.superseded_by is None
    assert "superseded_by" not in acc.as_json() and "superseded_by" not in weak.as_json()


def test_the_reason_names_a_crowded_shortlist_or_the_end_of_the_search():
    latest, accepted_at, _, bearing, _ = _search_state()
    screened = {1: {k: True for k in latest}, 2: {("bearing_compliance", "mesh1"): True}}
    supersede(latest, accepted_at, screened, {1: set(latest), 2: set()}, last_step=2)
    assert f"not among the {N_SHORTLIST} candidates cross-validated" in bearing.evidence

    latest, accepted_at, _, bearing, _ = _search_state()
    supersede(latest, accepted_at, {1: {k: True for k in latest}}, {1: set(latest)}, last_step=1)
    assert "the search ended at step 1" in bearing.evidence
