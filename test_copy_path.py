"""The copy path: each model file imports only torch, numpy, the standard library and the model files it
declares, and imports alone from a folder that holds only it and those files; the README's "Use a module
elsewhere" snippet runs as written."""
import ast
import os
import re
import shutil
import subprocess
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
# model file -> the model files it imports (declared here and in the README's file map)
MODEL_FILES = {
    "backbone.py": (),
    "radar.py": (),
    "bev.py": (),
    "losses.py": (),
    "decoder.py": ("bev.py",),
    "crisp.py": ("backbone.py", "bev.py", "decoder.py", "losses.py", "radar.py"),
    "detect.py": ("crisp.py",),
    "targets.py": (),
    "track.py": ("detect.py",),
    "mapseg.py": ("targets.py",),
    "occupancy.py": ("targets.py",),
    "motion.py": ("detect.py", "targets.py"),
    "plan.py": (),
    "e2e.py": ("crisp.py", "detect.py", "mapseg.py", "motion.py", "occupancy.py", "plan.py", "targets.py", "track.py"),
}
THIRD_PARTY = {"torch", "numpy"}


def closure(name):
    """The file and every model file it needs, transitively."""
    need, todo = set(), [name]
    while todo:
        f = todo.pop()
        if f not in need:
            need.add(f)
            todo += MODEL_FILES[f]
    return need


def top_imports(path):
    """Top-level package names of every import statement in the file (function-local ones included)."""
    names = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("name", sorted(MODEL_FILES))
def test_a_model_file_imports_only_torch_numpy_and_its_declared_model_files(name):
    repo_modules = {f[:-3] for f in os.listdir(HERE) if f.endswith(".py")}
    imported = top_imports(os.path.join(HERE, name))
    ours = imported & repo_modules
    assert ours == {f[:-3] for f in MODEL_FILES[name]}, f"{name} imports {sorted(ours)}"
    others = imported - repo_modules - THIRD_PARTY
    assert others <= set(sys.stdlib_module_names), f"{name} imports {sorted(others - set(sys.stdlib_module_names))}"


@pytest.mark.parametrize("name", sorted(MODEL_FILES))
def test_a_model_file_imports_from_a_folder_holding_only_it_and_its_dependencies(name, tmp_path):
    for f in closure(name):
        shutil.copy(os.path.join(HERE, f), tmp_path / f)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # -P: the repo folder is not on the path, only the copy's folder (the working directory, added below)
    code = f"import sys; sys.path.insert(0, '.'); import {name[:-3]}; print({name[:-3]}.__file__)"
    out = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert os.path.dirname(os.path.abspath(os.path.join(tmp_path, out.stdout.strip()))) == str(tmp_path)


def test_the_readme_snippet_runs_as_written():
    """The first ```python block of README.md (the radar-enhanced TSA dropped into another codebase)."""
    text = open(os.path.join(HERE, "README.md")).read()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README.md has no ```python block"
    exec(compile(blocks[0], "README.md snippet", "exec"), {"__name__": "readme_snippet"})
