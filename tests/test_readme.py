"""The README's examples run, as written (optax runs its docstring examples too), in
float64 (this process: conftest turns x64 on) and in float32, JAX's default, in a
fresh process with x64 off (x64 cannot be turned off for one test once arrays
exist)."""

import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
# The example turns x64 on itself; its float32 run drops that one line.
X64 = 'jax.config.update("jax_enable_x64", True)\n'
# The fitting block continues the example's imports.
FIT_PRELUDE = "import jax.numpy as jnp\nimport particlejax as pj\n"


def block(heading: str) -> str:
    """The first ```python block under `heading`."""
    text = README.read_text()
    found = re.search(rf"{re.escape(heading)}\s+```python\n(.*?)```", text, re.S)
    assert found, f"README: no python block under {heading!r}"
    return found.group(1)


def run_here(code: str) -> dict:
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    return namespace


def check_example(out: list[str], eps: float):
    assert out[0] == "(501, 2, 2)"
    # max |C| and the energy drift (m g L = 9.81): 1e-8 and 1e-6 in float64, as
    # the README says; in float32 a hundred ulps of the length and of m g L.
    assert float(out[1]) < max(1e-8, 100 * eps), out[1]
    assert float(out[2]) < max(1e-6, 100 * eps * 9.81), out[2]


def check_fit(out: list[str]):
    # The printed claims: ks = 100, error < 1e-4, and a stop by convergence.
    found = re.fullmatch(r"ks = 100, relative error (\S+)", out[0])
    assert found, out[0]
    assert float(found.group(1)) < 1e-4, out[0]
    reason, steps = out[1].split()
    assert reason in ("gtol", "rtol") and int(steps) < 20, out[1]


def test_readme_example_runs(capsys):
    run_here(block("## Example"))
    check_example(capsys.readouterr().out.split("\n"), 2.2e-16)


def test_readme_names_the_commands_ci_runs():
    ci = (README.parent / ".ci" / "run").read_text()
    assert (
        'pip install -e ".[test]"' in README.read_text()
        and 'pip install -e ".[test]"' in ci
    )
    assert "pytest -q" in README.read_text() and "pytest -q" in ci


def test_readme_fitting_example_runs(capsys):
    namespace = run_here(FIT_PRELUDE + block("## Fitting parameters to motion"))
    check_fit(capsys.readouterr().out.split("\n"))
    ks = float(namespace["fitted"].forces[0].ks[0])
    assert abs(ks - 100.0) / 100.0 < 1e-8  # float64 gets much closer
    assert namespace["result"].converged


def test_readme_examples_run_in_float32():
    example = block("## Example")
    assert X64 in example, "README: the example no longer turns x64 on"
    marker = "--- fit ---"
    code = (
        example.replace(X64, "")
        + f"print({marker!r})\n"
        + FIT_PRELUDE
        + block("## Fitting parameters to motion")
        + "assert fitted.forces[0].ks.dtype == jnp.float32\n"
    )
    env = {**os.environ, "JAX_ENABLE_X64": "0", "JAX_NUMPY_DTYPE_PROMOTION": "strict"}
    run = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    out = run.stdout.split("\n")
    at = out.index(marker)
    check_example(out[:at], 1.2e-7)
    check_fit(out[at + 1 :])


def main(argv=None) -> int:
    """`python tests/test_readme.py [--x64] [--cache DIR]`: time the README's fitting
    block (rollout and fit, after the imports) in this fresh process, optionally
    with JAX's persistent compilation cache in DIR; run it twice to see a cached
    start."""
    import argparse
    import time

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--x64", action="store_true", help="float64 (default float32)")
    parser.add_argument("--cache", metavar="DIR", help="persistent cache directory")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    import particlejax  # noqa: F401

    imported, cpu = time.perf_counter(), time.process_time()
    run_here(FIT_PRELUDE + block("## Fitting parameters to motion"))
    print(
        f"import {imported - start:.1f} s; README fit block "
        f"{time.perf_counter() - imported:.1f} s wall, "
        f"{time.process_time() - cpu:.1f} s CPU ("
        f"{'float64' if args.x64 else 'float32'}, cache "
        f"{args.cache or 'off'}, load {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def test_readme_gradient_example_agrees_with_central_differences(capsys):
    import jax.numpy as jnp
    import numpy as np

    import particlejax as pj

    ns = run_here(FIT_PRELUDE + block("### Gradients through a rollout"))
    out = capsys.readouterr().out.split("\n")
    h = 1e-6
    fd = (float(ns["tip"](1.0 + h)) - float(ns["tip"](1.0 - h))) / (2 * h)
    assert abs(float(out[0]) - fd) <= 1e-6 * abs(fd), (out[0], fd)
    g = jnp.asarray(ns["scene"].forces[0].g)
    moved = lambda gy: ns["reach"]((pj.Gravity(g.at[1].set(gy)),))
    fd_y = (float(moved(g[1] + h)) - float(moved(g[1] - h))) / (2 * h)
    printed = np.array(out[1].strip("[]").split(), dtype=float)
    assert abs(printed[1] - fd_y) <= 1e-6 * abs(fd_y), (out[1], fd_y)
