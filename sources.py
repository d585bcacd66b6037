"""The repository's own source files, and the cache entries keyed by them: a cached result (a trained row, a
rendered scene pool, per-scene records) is reused only while the code that produced it is unchanged, holds
data that loads without running code, and is set aside when it cannot be read.

    local_imports, source_hash   the repository files a program imports, and a hash of their source
    to_stored, from_stored       a nest of data with numpy arrays -> one that torch.load(weights_only=True) reads
    set_aside                    a damaged cache entry named in the log and renamed *.damaged

The bottom layer of the programs' files: it imports no repository file, so that any of them can import it.
"""
import ast
import hashlib
import os

import numpy as np
import torch

SOURCE_DIR = os.path.dirname(os.path.abspath(__file__))


def local_imports(start, root=SOURCE_DIR):
    """The repository files that `start` imports, directly or through each other (itself included), as paths
    relative to root (a head is "heads/track.py"), sorted: every file whose code a cached result can depend on,
    so that a new or moved module cannot be left out by hand."""
    def files_of(node):                                # the candidate files of one import statement
        if isinstance(node, ast.Import):
            return [a.name.replace(".", "/") + ".py" for a in node.names]
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            base = node.module.replace(".", "/")
            return [base + ".py"] + [f"{base}/{a.name}.py" for a in node.names]   # `from heads import track`
        return []
    seen, todo = set(), [start]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        with open(os.path.join(root, name)) as f:
            tree = ast.parse(f.read())
        todo += [p for n in ast.walk(tree) for p in files_of(n) if os.path.isfile(os.path.join(root, p))]
    return tuple(sorted(seen))


def source_hash(files):
    """sha1 over the source of `files` (in SOURCE_DIR): a result produced by other code gets another key."""
    h = hashlib.sha1()
    for name in files:
        with open(os.path.join(SOURCE_DIR, name), "rb") as f:
            h.update(name.encode() + b"\0" + f.read())
    return h.hexdigest()


# a numpy array is stored as {NDARRAY: tensor}: torch.load(weights_only=True) reads tensors, not arrays, and
# reading a cache must run no code
NDARRAY = "numpy.ndarray"
PLAIN = (bool, int, float, str, type(None))


def to_stored(x, where="x"):
    """A nest of dicts (str keys), lists and tuples of tensors, numpy arrays, bools, ints, floats, strings and
    None -> the same with every numpy array a {NDARRAY: tensor}; from_stored inverts it exactly. Anything else
    (a numpy scalar, an object) is refused with its place in the nest (`where`), as weights_only loading
    would refuse it."""
    if torch.is_tensor(x) or type(x) in PLAIN:
        return x
    if isinstance(x, np.ndarray):
        return {NDARRAY: torch.from_numpy(x.copy())}
    if type(x) is dict:
        bad = [k for k in x if type(k) is not str or k == NDARRAY]
        if bad:
            raise TypeError(f"{where}: expected a dict with string keys other than {NDARRAY!r}, got the key {bad[0]!r}")
        return {k: to_stored(v, f"{where}[{k!r}]") for k, v in x.items()}
    if type(x) in (list, tuple):
        return type(x)(to_stored(v, f"{where}[{i}]") for i, v in enumerate(x))
    raise TypeError(f"{where}: expected a tensor, numpy array, list, tuple, dict, bool, int, float, str or None "
                    f"to store, got {type(x).__module__}.{type(x).__qualname__}")


def from_stored(x):
    if type(x) is dict:
        return x[NDARRAY].numpy() if set(x) == {NDARRAY} else {k: from_stored(v) for k, v in x.items()}
    if type(x) in (list, tuple):
        return type(x)(from_stored(v) for v in x)
    return x


def set_aside(entry, files, err, tag, log):
    """A damaged cache entry (the error `err` reading it): named in the log, its `files` renamed *.damaged so
    that the entry is recomputed and the bad copy kept for a look."""
    log(f"[{tag}] damaged cache entry {entry} ({type(err).__name__}: {(str(err).splitlines() or [''])[0]}): "
        f"set aside as *.damaged, the entry is recomputed")
    for f in files:
        if os.path.exists(f):
            os.replace(f, f + ".damaged")
