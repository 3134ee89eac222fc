"""The notebooks: each executed top to bottom by the suite (they use small sizes, and run last
so that they read the programs they share with the tests from the persistent cache), and each
stored notebook checked statically — executed top to bottom without errors, and every `jaxego`
name and keyword it uses exists in the current API (a fast, clear failure when an API change
leaves a notebook behind)."""

import ast
import importlib
import inspect
import re
from pathlib import Path

import nbclient
import nbformat
import pytest

import jaxego

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
IDS = [p.name for p in NOTEBOOKS]


def _code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def _errors(nb):
    return [o for c in _code_cells(nb) for o in c.get("outputs", [])
            if o.get("output_type") == "error"]  # fmt: skip


def _api_problems(source: str) -> list[str]:
    """Every `jaxego` name that `source` imports or reaches by attributes, and every keyword it
    passes to a `jaxego` callable, checked against the imported package: the problems found."""
    tree = ast.parse(re.sub(r"(?m)^\s*[%!].*$", "", source))
    bound: dict[str, object] = {}
    problems: list[str] = []

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "jaxego":
                    mod = importlib.import_module(alias.name)
                    bound[alias.asname or "jaxego"] = mod if alias.asname else jaxego
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "jaxego":
            mod = importlib.import_module(node.module)
            for alias in node.names:
                if not hasattr(mod, alias.name):
                    problems.append(f"{node.module} has no {alias.name}")
                else:
                    bound[alias.asname or alias.name] = getattr(mod, alias.name)

    def resolve(expr):
        """The object a `name.attr.attr` chain rooted at a bound jaxego name denotes (None
        when the chain is not one); a missing attribute is a problem."""
        if isinstance(expr, ast.Name):
            return bound.get(expr.id)
        if isinstance(expr, ast.Attribute) and isinstance(expr.value, (ast.Name, ast.Attribute)):
            base = resolve(expr.value)
            if base is None:
                return None
            if not hasattr(base, expr.attr):
                problems.append(f"{ast.unparse(expr.value)} has no {expr.attr}")
                return None
            return getattr(base, expr.attr)
        return None

    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            resolve(node)
        if isinstance(node, ast.Call) and (fn := resolve(node.func)) is not None:
            try:
                sig = inspect.signature(fn)
            except (TypeError, ValueError):
                continue
            # unknown keywords and surplus positional arguments (`bind_partial` does not ask
            # for the required ones: the notebook may pass them by a starred argument)
            names = [k.arg for k in node.keywords if k.arg is not None]
            npos = 0 if any(isinstance(a, ast.Starred) for a in node.args) else len(node.args)
            try:
                sig.bind_partial(*([None] * npos), **dict.fromkeys(names))
            except TypeError as err:
                problems.append(f"{ast.unparse(node.func)}(...): {err}")
    return list(dict.fromkeys(problems))  # a chain inside a call is walked twice


def test_api_check_finds_what_is_gone():
    """The static check can fail: a missing module name, attribute and keyword are found."""
    src = (
        "import jaxego\nfrom jaxego import sim, no_such_module\n"
        "from jaxego.experiments import registration_study\n"
        "jaxego.sim.no_such_function()\n"
        "registration_study(None, num_trials=3, no_such_keyword=1)\n"
        "sim.simulate_stereo_pair\n"
    )
    problems = _api_problems(src)
    assert len(problems) == 3, problems
    assert "jaxego has no no_such_module" in problems[0]
    assert any("no_such_function" in p for p in problems)
    assert any("no_such_keyword" in p for p in problems)
    assert _api_problems("import jaxego\njaxego.scan_match\n") == []


@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_notebook_is_stored_executed_and_uses_the_current_api(path):
    nb = nbformat.read(path, as_version=4)
    cells = _code_cells(nb)
    assert cells
    # stored as run: every code cell executed once, top to bottom, in one kernel, no errors
    assert [c.execution_count for c in cells] == list(range(1, len(cells) + 1))
    assert not _errors(nb)
    assert any(o.get("output_type") == "display_data" for c in cells for o in c.outputs)
    assert _api_problems("\n".join(c.source for c in cells)) == []


@pytest.mark.heavy
@pytest.mark.parametrize("path", NOTEBOOKS, ids=IDS)
def test_notebook_executes(path):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    assert not _errors(nb)
