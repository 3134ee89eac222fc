"""Reproductions of the papers' experiments, as functions returning arrays and tables."""

from .._sharding import (
    agree as agree,
    gather as gather,
    initialize_distributed as initialize_distributed,
    is_writer as is_writer,
    map_trials_sharded as map_trials_sharded,
    replicated as replicated,
    study_mesh as study_mesh,
    trial_mesh as trial_mesh,
)
from ._egomotion_study import (
    calibrate_match_correlation as calibrate_match_correlation,
    corridor_experiment as corridor_experiment,
    method_parameters as method_parameters,
    room_trials as room_trials,
    study_method as study_method,
    study_room as study_room,
    table_one as table_one,
    table_one_markdown as table_one_markdown,
)
from ._registration_study import (
    RegistrationStudy as RegistrationStudy,
    TrialMetrics as TrialMetrics,
    paper_b_motion as paper_b_motion,
    registration_study as registration_study,
    registration_trial as registration_trial,
    study_table_rows as study_table_rows,
)
from ._report import (
    check_paper_claims as check_paper_claims,
    registration_markdown as registration_markdown,
    write_registration_tables as write_registration_tables,
)
from ._scan_match_study import (
    MatchTrials as MatchTrials,
    TrialDiffs as TrialDiffs,
    calibrate_kappa as calibrate_kappa,
    match_nll as match_nll,
    match_trials as match_trials,
    nees_band as nees_band,
    plan_for_scene as plan_for_scene,
    recommended_parameters as recommended_parameters,
    scan_match_markdown as scan_match_markdown,
    scan_match_study as scan_match_study,
    summarize_trials as summarize_trials,
    trial_diffs as trial_diffs,
    trials_from_diffs as trials_from_diffs,
)
from ._stereo_lab import (
    LabCase as LabCase,
    lab_case as lab_case,
    lab_table_markdown as lab_table_markdown,
    lab_table_rows as lab_table_rows,
)
