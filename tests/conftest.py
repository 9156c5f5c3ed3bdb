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
    "test_implicit.py::test_direct_solve_agrees_with_cg",
    "test_implicit.py::test_float32_iterative_stall_says_what_to_try",
    "test_implicit.py::test_fit_takes_the_direct_solve_and_recovers_ks",
    "test_bench.py::test_stiff_springs_gradients_agree_with_central_differences",
    "test_bench.py::test_gradient_bench_reports_the_best_of_fresh_processes",
    "test_block_tridiagonal.py::test_gradient_reuses_the_factorisation",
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
    # Over ~9.4 s of wall time each on a quiet machine (the same clock, after the
    # list above moved): the second tier.
    "test_gradient_cost.py::test_isolated_steps_give_the_plain_loops_gradient",
    "test_gradients.py::test_zero_length_save_intervals_are_finite",
    "test_ensemble.py::test_sharded_ensemble_equals_single_device_and_lives_on_four",
    "test_integrate.py::test_a_run_continues_from_its_own_last_state",
    "test_integrate.py::test_fixed_steps_are_the_steps_asked_for",
    "test_integrate.py::test_every_diffrax_solver_goes_through_the_same_call[Kvaer",
    "test_integrate.py::test_rk4_matches_diffrax_runge_kutta_of_its_tableau",
    "test_multipliers.py::test_sparsity_pattern_gives_the_dense_system_and_positive",
    "test_large_steps.py::test_convergence_order_on_the_pendulum",
    "test_large_steps.py::test_fast_projection_substeps_save_states_on_the_manifold",
    "test_large_steps.py::test_ensemble_matches_single_rollouts",
    "test_large_steps.py::test_save_every_keeps_the_same_steps",
    "test_large_steps.py::test_rattle_substeps_are_the_smaller_steps",
    "test_scenes.py::test_pendulum_three_ways_agree_with_the_elliptic_period",
    "test_scenes.py::test_cloth_dense_and_cg_agree",
    "test_driven.py::test_native_time_equals_clock_particle",
    "test_driven.py::test_hoop_small_oscillations_at_the_closed_form_frequency",
    "test_driven.py::test_driven_scene_in_float32",
    "test_fit.py::test_recovers_every_spring_of_a_noisy_lattice_batch",
    "test_fit.py::test_recovers_one_spring_constant_noise_free",
    "test_io.py::test_streamed_rollout_is_simulate_bit_for_bit[8-2.035-500-5]",
    "test_reference.py::test_rk4_convergence_order_on_the_constrained_pendulum",
    # The three share one 6x6 cloth fit (~35 s): one run pays for it.
    "test_fit_scale.py::test_every_spring_constant_of_a_cloth_from_noisy_positions",
    "test_fit_scale.py::test_callback_sees_every_iteration_in_order",
    "test_fit_scale.py::test_the_plain_fit_reaches_the_same_answer",
    # Over ~12 s of wall time each (`pytest -q --durations=50`, quiet machine,
    # 2026-12-24: the README's command took 8:40 with them).
    "test_implicit.py::test_newton_steps_converge_to_backward_euler",
    "test_multipliers.py::test_cg_reports_a_capped_solve_as_not_converged[sparse]",
    "test_properties.py::test_energy_and_constraints_over_a_rollout",
    "test_implicit.py::test_spring_cloth_at_frame_rate_stretches_no_more_than_rk4_a",
    "test_large_steps.py::test_cloth_substeps_hold_the_strain_at_every_frame",
    "test_bench.py::test_stiff_springs_sensitivity_is_the_motions_derivative",
    "test_cli.py::test_float32_run_of_a_24x24_rod_cloth",
    "test_bench.py::test_large_steps_bench_runs_in_float32",
    # Over ~11 s each (the same durations): the README's command took 9:21 in a
    # fresh-clone .ci/run on 2026-12-24, when this machine ran ~1.5x slow (MuJoCo's
    # 8-link chain 15.8 against 10.4 us a step the day before).
    "test_readme.py::test_readme_examples_run_in_float32",
    "test_distributed.py::test_readme_recipe_equals_one_process_bit_for_bit",
    "test_large_steps.py::test_throw_false_reports_a_projection_that_does_not_conve",
    "test_multipliers.py::test_cg_on_a_chain_converges_at_once_with_the_chain_preco",
    "test_gradient_cost.py::test_isolated_steps_stop_at_a_blow_up_as_the_plain_loop",
    "test_call_overhead.py::test_what_is_remembered_goes_with_its_objects",
    "test_large_steps.py::test_pendulum_at_a_large_step_rattle_holds_where_rk4_blow",
    "test_gradients.py::test_gradient_with_respect_to_a_wire_parameter_from_a_fixed",
)


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        name = item.nodeid.split("/")[-1]
        if name.startswith(SLOW):
            item.add_marker(pytest.mark.slow)
