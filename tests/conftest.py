"""Accuracy tests run in float64: x64 is on for the whole suite, with strict dtype
promotion so an accidental float32 (or int) mix is an error, not a silent cast."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


# The slowest tests (over ~20 s each on this 2-core machine, measured with
# `pytest -q --durations=40`): deselected from the README's test command by the
# `slow` marker and run by .ci/run right after it (`pytest -q -m slow`). The small
# notebook runs are here too: .ci/run runs every notebook at full size as well.
SLOW = (
    "test_notebooks.py::test_notebook_runs",
    # Both share one fresh-process fixture (about 2 minutes): one run pays for it.
    "test_entry_points.py::test_every_scene_and_solver_traces_and_agrees",
    "test_entry_points.py::test_first_jit_grad_and_vmap_of_rollouts",
    "test_io_kill.py::test_killed_writers_resume_to_one_run",
    "test_gradients.py::test_gradients_match_central_differences_and_float32",
    "test_fit.py::test_multiple_shooting_recovers_a_chaotic_double_pendulum",
    "test_fit.py::test_forward_mode_equals_reverse_mode_and_finite_differences",
    "test_fit.py::test_the_fit_takes_the_same_steps_in_either_mode",
    "test_fit.py::test_levenberg_marquardt_needs_far_fewer_iterations_than_lbfgs",
    "test_fit.py::test_float32_fit_in_a_fresh_process",
    "test_fit.py::test_default_choice_by_unknowns_and_what_it_reports",
    "test_fixed_steps.py::test_gradient_through_blocks_matches_central_differences",
    "test_fixed_steps.py::test_reverse_memory_grows_slower_than_the_steps",
    "test_implicit.py::test_save_every_ensemble_and_float32",
    "test_implicit.py::test_gradients_match_central_differences",
    "test_large_steps.py::test_rattle_gradients_match_central_differences",
    "test_large_steps.py::test_rattle_blow_up_is_reported_not_a_nan_gradient",
    "test_large_steps.py::test_cloth_at_frame_rate_fast_projection_holds_where_rk4",
    "test_distributed.py::test_a_blow_up_raises_the_same_error_in_every_process",
    "test_properties.py::test_moving_the_whole_scene_moves_the_result",
    "test_driven.py::test_gradient_wrt_hoop_speed_matches_finite_differences",
    "test_driven.py::test_drive_work_balances_energy_tether_and_hoop",
    "test_io.py::test_streamed_rollout_is_simulate_for_any_whole_t1",
    "test_reliability.py::test_empty_constraint_blocks_at_every_rollout_entry_point",
    # Over ~17 s of CPU each (a per-test CPU clock, `time.process_time`, this
    # session): the README's command stays under 10 minutes on 2 cores.
    "test_io.py::test_saved_multipliers_survive_a_file",
    "test_fit.py::test_recovers_every_rod_length_of_a_chain_from_noisy_motion",
    "test_fit.py::test_auto_chooses_its_solver_before_the_trace",
    "test_scenes.py::test_beads_stay_on_their_wires",
    "test_implicit.py::test_first_order_against_the_exact_motion",
    "test_implicit.py::test_spring_cloth_at_frame_rate_pins_exact_where_rk4_blows_up",
    "test_reliability.py::test_a_scene_of_a_new_shape_compiles_its_check_and_its",
    "test_multipliers.py::test_cg_preconditioned_by_chain_runs_takes_fewer_iteration",
    "test_gradients.py::test_gradient_with_respect_to_rod_length_from_a_fixed_state",
    # The three share one 6x6 cloth fit (~35 s): one run pays for it.
    "test_fit_scale.py::test_every_spring_constant_of_a_cloth_from_noisy_positions",
    "test_fit_scale.py::test_callback_sees_every_iteration_in_order",
    "test_fit_scale.py::test_the_plain_fit_reaches_the_same_answer",
)


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        name = item.nodeid.split("/")[-1]
        if name.startswith(SLOW):
            item.add_marker(pytest.mark.slow)
