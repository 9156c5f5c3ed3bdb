"""The README's example runs, as written (optax runs its docstring examples too)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs(capsys):
    text = README.read_text()
    block = re.search(r"## Example\s+```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    out = capsys.readouterr().out.split("\n")
    assert out[0] == "(501, 2, 2)"
    assert float(out[1]) < 1e-8  # max |C|
    assert float(out[2]) < 1e-6  # energy drift


def test_readme_names_the_commands_ci_runs():
    ci = (README.parent / ".ci" / "run").read_text()
    assert (
        'pip install -e ".[test]"' in README.read_text()
        and 'pip install -e ".[test]"' in ci
    )
    assert "pytest -q" in README.read_text() and "pytest -q" in ci


def test_readme_fitting_example_runs(capsys):
    text = README.read_text()
    block = re.search(
        r"## Fitting parameters to motion\s+```python\n(.*?)```", text, re.S
    ).group(1)
    namespace: dict = {}
    exec(
        compile(
            "import jax.numpy as jnp\nimport particlejax as pj\n" + block,
            "README.md",
            "exec",
        ),
        namespace,
    )
    ks = float(namespace["fitted"].forces[0].ks[0])
    assert abs(ks - 100.0) / 100.0 < 1e-4
