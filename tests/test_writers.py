"""Every result, table, row cache, submission and benchmark file is written through checkpoint.py's atomic
writers (atomic_save for tensors, atomic_write_json / write_json for JSON), and those keep the previous file
intact and name the file when a write fails (a full disk, a file-size limit)."""
import ast
import json
import os
import pathlib
import subprocess
import sys

import pytest

import checkpoint

ROOT = pathlib.Path(__file__).resolve().parents[1]
# the file writes that are not results, each with why: the run's log is appended line by line so that a killed
# run keeps it; figures are redrawn by any run; bench.py resets the kernel's page counters
ALLOWED = {("cli.py", "log.txt"), ("data.py", "savefig"), ("downstream.py", "savefig"),
           ("forecast_eval.py", "savefig"), ("bench.py", "/proc/self/clear_refs")}
WRITE_MODES = ("w", "a", "x", "+")


def direct_writes(path):
    """(line, source text) of every call in the file that writes a file other than through checkpoint.py: open()
    with a write mode, torch.save, json.dump, np.save / savez, Path.write_text / write_bytes, savefig."""
    src = path.read_text()
    out = []
    for node in ast.walk(ast.parse(src)):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
        owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
        hit = name in ("write_text", "write_bytes", "savefig", "savez", "savez_compressed") \
            or (name == "save" and owner in ("torch", "np", "numpy")) or (name == "dump" and owner == "json")
        if name in ("open", "fdopen"):
            modes = [a.value for a in node.args[1:2] if isinstance(a, ast.Constant)]
            modes += [k.value.value for k in node.keywords if k.arg == "mode" and isinstance(k.value, ast.Constant)]
            hit = any(isinstance(m, str) and any(c in m for c in WRITE_MODES) for m in modes)
        if hit:
            out.append((node.lineno, ast.get_source_segment(src, node)))
    return out


def test_no_file_is_written_outside_the_atomic_writers():
    files = sorted(p for p in [*ROOT.glob("*.py"), *ROOT.glob("heads/*.py")] if p.name != "checkpoint.py")
    bad = [f"{p.name}:{line}: {text}" for p in files for line, text in direct_writes(p)
           if not any(p.name == f and key in text for f, key in ALLOWED)]
    assert not bad, "write through checkpoint.atomic_save / atomic_write_json instead:\n" + "\n".join(bad)


def test_the_scan_sees_each_kind_of_direct_write(tmp_path):
    """The scan above is not blind: each way of writing a file in place is found."""
    probe = tmp_path / "probe.py"
    probe.write_text("import json, torch, numpy as np\n"
                     "json.dump({}, open('r.json', 'w'))\n"
                     "torch.save({}, 'rows.pt')\n"
                     "np.save('a.npy', [1])\n"
                     "open('sub.json', mode='wb').write(b'')\n"
                     "import pathlib; pathlib.Path('b.json').write_text('{}')\n"
                     "open('read.json').read()\n")
    assert sorted(line for line, _ in direct_writes(probe)) == [2, 2, 3, 4, 5, 6]


def test_a_json_write_on_a_full_disk_keeps_the_previous_file_and_names_it(tmp_path):
    path = str(tmp_path / "results.json")
    checkpoint.atomic_write_json({"mAP": 0.5}, path)                      # the previous results
    os.symlink("/dev/full", path + ".tmp")                                # every write: ENOSPC
    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.atomic_write_json({"mAP": 0.7, "per_scene": list(range(100_000))}, path)
    assert str(e.value) == f"could not write {path}: no space left on device (ENOSPC)"
    assert not os.path.lexists(path + ".tmp")
    assert json.load(open(path)) == {"mAP": 0.5}


def test_a_json_write_over_the_file_size_limit_keeps_the_previous_file_and_names_it(tmp_path):
    """RLIMIT_FSIZE (EFBIG) in a subprocess, SIGXFSZ ignored as under a shell's `ulimit -f`."""
    path = str(tmp_path / "table.json")
    checkpoint.atomic_write_json({"rows": [1, 2]}, path)
    code = ("import resource, signal, checkpoint\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))\n"
            f"checkpoint.atomic_write_json({{'rows': list(range(100000))}}, {path!r})\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert f"could not write {path}: file too large (EFBIG)" in proc.stderr
    assert json.load(open(path)) == {"rows": [1, 2]} and not os.path.lexists(path + ".tmp")
