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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the repository root
# model file -> the model files it imports (declared here and in the README's file map); paths from the root
MODEL_FILES = {
    "backbone.py": (),
    "radar.py": (),
    "bev.py": (),
    "bev_fast.py": ("bev.py",),
    "losses.py": (),
    "decoder.py": ("bev.py",),
    "crisp.py": ("backbone.py", "bev.py", "bev_fast.py", "decoder.py", "losses.py", "radar.py"),
    "targets.py": (),
    "heads/detect.py": ("targets.py",),
    "heads/nuscenes_eval.py": ("targets.py",),
    "heads/track.py": ("heads/nuscenes_eval.py", "targets.py"),
    "heads/mapseg.py": ("targets.py",),
    "heads/occupancy.py": ("targets.py",),
    "heads/motion.py": ("heads/detect.py", "heads/nuscenes_eval.py", "targets.py"),
    "heads/plan.py": (),
    "e2e.py": ("crisp.py", "heads/detect.py", "heads/mapseg.py", "heads/motion.py", "heads/occupancy.py",
               "heads/plan.py", "heads/track.py", "targets.py"),
}
HEADS = sorted(f for f in MODEL_FILES if f.startswith("heads/"))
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


def module(path):
    return path[:-3].replace("/", ".")


def top_imports(path):
    """Module names of every import statement in the file (function-local ones included): "heads.detect"
    stays whole, "torch.nn" is "torch"."""
    names = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names |= {f"heads.{a.name}" for a in node.names} if node.module == "heads" else {node.module}
    return {n if n.startswith("heads.") else n.split(".")[0] for n in names}


def repo_modules():
    top = {f[:-3] for f in os.listdir(ROOT) if f.endswith(".py")}
    return top | {"heads." + f[:-3] for f in os.listdir(os.path.join(ROOT, "heads")) if f.endswith(".py")} | {"heads"}


@pytest.mark.parametrize("name", sorted(MODEL_FILES))
def test_a_model_file_imports_only_torch_numpy_and_its_declared_model_files(name):
    ours_all = repo_modules()
    imported = top_imports(os.path.join(ROOT, name))
    ours = imported & ours_all
    assert ours == {module(f) for f in MODEL_FILES[name]}, f"{name} imports {sorted(ours)}"
    others = imported - ours_all - THIRD_PARTY
    assert others <= set(sys.stdlib_module_names), f"{name} imports {sorted(others - set(sys.stdlib_module_names))}"


def test_no_head_imports_the_backbone_and_only_e2e_joins_them():
    backbone = {"crisp", "bev", "bev_fast", "backbone", "radar", "decoder", "losses"}
    for head in HEADS:
        assert not {module(f) for f in closure(head)} & backbone, head
    # among the library files (the programs, run as `python X.py`, may use both)
    joiners = [f for f in MODEL_FILES if top_imports(os.path.join(ROOT, f)) & backbone
               and top_imports(os.path.join(ROOT, f)) & {module(h) for h in HEADS}]
    assert joiners == ["e2e.py"], joiners


def copy_closure(name, dest):
    for f in closure(name):
        os.makedirs(os.path.dirname(os.path.join(dest, f)), exist_ok=True)
        shutil.copy(os.path.join(ROOT, f), os.path.join(dest, f))


@pytest.mark.parametrize("name", sorted(MODEL_FILES))
def test_a_model_file_imports_from_a_folder_holding_only_it_and_its_dependencies(name, tmp_path):
    copy_closure(name, tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # -P: the repo folder is not on the path, only the copy's folder (the working directory, added below);
    # a head's folder holds no __init__.py in the copy, so `heads` is a namespace package there
    code = f"import sys; sys.path.insert(0, '.'); import {module(name)} as m; print(m.__file__)"
    out = subprocess.run([sys.executable, "-P", "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert os.path.abspath(os.path.join(tmp_path, out.stdout.strip())) == str(tmp_path / name)


def run_alone(code, folder, files):
    """Run `code` with -P from `folder`, holding only `files` (paths from the root) and the script."""
    for f in files:
        shutil.copy(os.path.join(ROOT, f), folder / os.path.basename(f))
    (folder / "script.py").write_text(code)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, "-P", "script.py"], cwd=folder, env=env, capture_output=True, text=True,
                          timeout=120)


def test_the_readme_snippet_runs_as_written_beside_bev_py_alone(tmp_path):
    """The first ```python block of README.md (the radar-enhanced TSA dropped into another codebase), from a
    folder holding only bev.py: the plain path."""
    text = open(os.path.join(ROOT, "README.md")).read()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README.md has no ```python block"
    out = run_alone("import sys; sys.path.insert(0, '.')\n" + blocks[0], tmp_path, ["bev.py"])
    assert out.returncode == 0, out.stderr


BEV_ALONE = """
import sys; sys.path.insert(0, '.')
import torch
import bev
torch.manual_seed(0)
B, H, W, C, pc = 2, 3, 5, 16, [-6.0, -4.0, -5.0, 6.0, 4.0, 3.0]
enc = bev.BEVEncoder(C, 2, 2, pc, (H, W), 2, 4, tsa_points=2, sca_points=4, rca_points=2, ffn_dim=24)
feats = [torch.randn(B, 2, C, 6, 12), torch.randn(B, 2, C, 3, 6)]
l2i = torch.eye(4).expand(B, 2, 4, 4)
out = enc(feats, l2i, (48, 96), torch.randn(B, 5), hist=torch.randn(B, C, H, W), radar_map=torch.randn(B, C, 4, 6))
out.square().mean().backward()
assert out.shape == (B, C, H, W) and torch.isfinite(out).all()
assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.layers[1].parameters())
"""


def test_bev_py_alone_runs_the_whole_encoder_forward_and_backward(tmp_path):
    """bev.py's plain core, from a folder holding only it: every layer part (TSA, SCA, RCA, MIG, FFN) trains."""
    out = run_alone(BEV_ALONE, tmp_path, ["bev.py"])
    assert out.returncode == 0, out.stderr
