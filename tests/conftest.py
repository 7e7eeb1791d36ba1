"""Fixtures shared by the test modules, the ``slow`` marks of the tests listed in :data:`SLOW`, and
``--cpu-times FILE``: each test's wall time, CPU time and its child processes' CPU time."""

import collections
import os
import resource
import time
import warnings

# OpenMP threads that wait for work sleep instead of spinning (as train.py sets for itself): read once,
# when torch loads its runtime, so before the import below; the processes the tests start inherit it.
# A policy set by the caller is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402
from _helpers import kernel_for_session  # noqa: E402

#: Tests marked ``slow`` here (a file: all its tests; ``file::function``: every case of it): those
#: that take about 3 s or more (``pytest --durations=0``), or that share a module fixture of that cost. A new slow test takes ``@pytest.mark.slow`` (or a module's
#: ``pytestmark``) in its own file instead; this list is for tests already there.
SLOW = frozenset({
    "tests/integration/test_distributed.py",
    "tests/integration/test_peers.py",
    "tests/integration/test_cli_errors.py::test_train_py_under_ulimit_v_refuses_instead_of_a_memory_error",
    "tests/integration/test_docs.py::test_the_guides_python_blocks_run_and_print_what_the_guide_quotes",
    "tests/integration/test_fast_path.py::test_a_zero_generator_state_cannot_hang_the_c_kernels",
    "tests/integration/test_fast_path.py::test_fast_and_general_paths_learn_the_same_curves_across_seeds",
    "tests/integration/test_fast_path.py::test_fused_kernel_equals_the_librarys_learner_in_float32_within_a_derived_bound",  # noqa: E501
    "tests/integration/test_fast_path.py::test_fused_kernel_equals_the_librarys_learner_on_the_same_draws_in_float64",
    "tests/integration/test_fast_path.py::test_not_applicable_cases_and_clean_fallback",
    "tests/integration/test_fast_path.py::test_sigint_stops_a_long_advance_within_a_second_or_so",
    "tests/integration/test_fast_path.py::test_the_float32_bound_rejects_a_kernel_with_a_step_size_10_percent_off",
    "tests/integration/test_faults.py::test_sigkill_after_a_time_based_checkpoint_resumes_bit_identical_with_unique_tensorboard_steps",  # noqa: E501
    "tests/integration/test_faults.py::test_sigterm_mid_run_saves_and_exits_143_a_second_resume_meanwhile_is_refused_and_resuming_is_bit_identical",  # noqa: E501
    "tests/integration/test_gym_training.py::test_trials_mode_on_cartpole_gives_a_band_across_independent_trials",
    "tests/integration/test_library_hygiene.py::test_plotting_and_logging_leave_the_backend_and_pyplot_alone",
    "tests/integration/test_library_hygiene.py::test_torchsga_and_envs_import_without_matplotlib_and_gymnasium",
    "tests/integration/test_train.py::test_ctrl_c_saves_a_checkpoint_and_exits_cleanly",
    "tests/integration/test_train.py::test_resume_is_bit_identical_to_the_uninterrupted_run",
    "tests/integration/test_train.py::test_train_script_entry_point_runs",
    "tests/unit/envs/test_crawler_env.py::test_start_state_uniform_within_limits_body_at_zero",
    "tests/unit/envs/test_crawler_model.py::test_motor_displacement_is_uniform_8_16_in_commanded_direction",
    "tests/unit/envs/test_crawler_obs.py::test_sensor_noise_statistics",
    "tests/unit/envs/test_crawler_task.py::test_reversed_gait_crawls_backward",
    "tests/unit/envs/test_crawler_task.py::test_scripted_gait_crawls_at_least_one_unit_per_step",
    "tests/unit/envs/test_crawler_task.py::test_uniformly_random_policy_averages_about_zero",
    "tests/unit/envs/test_env_protocol.py::test_a_users_registered_env_passes_the_checker_and_trains_through_train_py",
    "tests/unit/envs/test_pomdp.py::test_aliased_cycle_every_deterministic_memoryless_policy_gets_stuck",
    "tests/unit/experiment/test_modes.py::test_shared_mode_on_a_tensor_env_learns_one_policy_over_many_envs",
    "tests/unit/experiment/test_modes.py::test_the_criterion_rejects_a_learner_that_does_not_learn",
    "tests/unit/experiment/test_modes.py::test_train_py_on_the_aliased_cycle_reaches_the_best_memoryless_neighbourhood",
    "tests/unit/experiment/test_sweep.py::test_a_sweep_resumes_like_a_run",
    "tests/unit/experiment/test_sweep.py::test_every_setting_computes_what_a_plain_run_of_it_computes",
    "tests/unit/learners/test_per_env.py::test_composes_with_adam_and_gradient_clipping",
    "tests/unit/learners/test_per_env.py::test_traces_with_sgd_equal_sga_optimizer_to_the_bit_in_float32",
    "tests/unit/learners/test_trial_streams.py::test_a_run_splits_into_trial_blocks_bit_for_bit",
    "tests/unit/learners/test_trial_streams.py::test_crawler_env_i_is_the_same_in_any_batch",
    "tests/unit/optim/test_sga.py::test_flushing_subnormal_traces_changes_no_weight",
    "tests/unit/optim/test_theorem1.py::test_time_average_of_sga_update_converges_to_theorem1_gradient",
})


@pytest.hookimpl(tryfirst=True)  # before -m selects by marks
def pytest_collection_modifyitems(config, items):
    modules = {}
    for item in items:
        path, _, rest = item.nodeid.partition("::")
        modules.setdefault(path, getattr(item, "module", None))
        if path in SLOW or f"{path}::{rest.split('[')[0]}" in SLOW:
            item.add_marker(pytest.mark.slow)
    for entry in sorted(SLOW):
        path, _, name = entry.partition("::")
        module = modules.get(path)
        if path in modules and name and module is not None and not hasattr(module, name):
            warnings.warn(pytest.PytestWarning(f"tests/conftest.py SLOW names {entry}, which {path} does not define"))


@pytest.fixture(scope="session", autouse=True)
def one_intra_op_thread_per_session():
    """Transcendental kernels (exp, log, softmax, logsigmoid) enter torch's OpenMP pool even for
    ``[K, 4]`` inputs; on a loaded machine with few cores each call can then wait a scheduler slice
    (~16 ms) for a descheduled worker, and a 3,000-env POMDP step takes 16 ms instead of 0.5 ms. So
    every test runs with one intra-op thread (restored at the end of the session); a test of
    several threads sets them itself (``torch.set_num_threads``, or ``threads=`` of the fused kernel),
    and the processes the tests start keep torch's default unless their test sets
    ``OMP_NUM_THREADS``."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def one_intra_op_thread():
    """One intra-op thread for a test that sets other counts meanwhile: restored to the session's one
    after it. Modules use it with ``pytestmark = pytest.mark.usefixtures("one_intra_op_thread")``."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session", autouse=True)
def fused_kernel(tmp_path_factory):
    """The fused C kernel, loaded once before any test (see _helpers.kernel_for_session): compiled at
    most once per session, into a session folder, where the install did not build a matching one."""
    with kernel_for_session(tmp_path_factory.mktemp("kernel_cache")) as lib:
        yield lib


# ---- --cpu-times: what each test costs, in CPU seconds (a measure a busy machine changes less than wall time)


def pytest_addoption(parser):
    parser.addoption("--cpu-times", metavar="FILE", default=None,
                     help="write each test's wall s, CPU s (this process, all threads) and CPU s of the child "
                          "processes it waited for (setup, call and teardown) to FILE, tab-separated, and print "
                          "the 15 costliest files")


def _clock():
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.perf_counter(), time.process_time(), children.ru_utime + children.ru_stime


_started: dict[str, tuple[float, float, float]] = {}
_costs: list[tuple[str, float, float, float]] = []


def pytest_runtest_logstart(nodeid, location):
    _started[nodeid] = _clock()


def pytest_runtest_logfinish(nodeid, location):
    if nodeid in _started:
        before = _started.pop(nodeid)
        _costs.append((nodeid, *(b - a for a, b in zip(before, _clock()))))


def pytest_terminal_summary(terminalreporter, config):
    path = config.getoption("--cpu-times")
    if not path:
        return
    with open(path, "w") as f:
        f.writelines(f"{node}\t{wall:.3f}\t{cpu:.3f}\t{children:.3f}\n" for node, wall, cpu, children in _costs)
    files = collections.defaultdict(lambda: [0.0, 0.0, 0.0, 0])
    for node, *costs in _costs:
        row = files[node.split("::")[0]]
        for i, c in enumerate(costs):
            row[i] += c
        row[3] += 1
    total = [sum(row[i] for row in files.values()) for i in range(3)]
    write = terminalreporter.write_line
    write(f"cpu times ({path}): {len(_costs)} tests, wall {total[0]:.1f} s, CPU {total[1]:.1f} s, "
          f"child processes' CPU {total[2]:.1f} s; the 15 costliest files (CPU + children):")
    for name, (wall, cpu, children, n) in sorted(files.items(), key=lambda kv: -(kv[1][1] + kv[1][2]))[:15]:
        write(f"{cpu + children:7.1f} s  (wall {wall:6.1f}, CPU {cpu:6.1f}, children {children:6.1f}, {n:3d} tests)  {name}")
