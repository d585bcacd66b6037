"""Writes docs/annotated.html: each of the paper's Eq. (1)-(18), typeset, beside the code that computes it.

    python docs/annotate.py                 # -> docs/annotated.html
    python docs/annotate.py --screenshot    # and docs/annotated.png (headless Chromium through selenium)

The page is read from the source every time it is built, so it follows the code. Each equation is found by
the `Eq. (n)` comments and docstrings of the model files (*.py at the root, heads/*.py): the function that
computes it is shown whole, highlighted, with the lines that cite it marked; the tests that pin it are found
in tests/*.py (by the equation number, else by the name of its code) and the differences in
docs/differences.md. An equation that no code computes, or that no test covers, stops the build with an
error naming it. The page is static and self-contained: the equations are SVG data URIs typeset by
matplotlib's mathtext, the code is highlighted here with the standard `tokenize` module, and nothing is
fetched when it is viewed. Imports the standard library and matplotlib; selenium only for --screenshot.
"""
import argparse
import ast
import base64
import builtins
import html
import importlib.util
import io
import keyword
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tokenize
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
N_EQUATIONS = 18
# where a tie between two functions computing one equation goes: the paper's files first
FILE_ORDER = ("bev.py", "radar.py", "decoder.py", "losses.py", "crisp.py", "backbone.py")

# --------------------------------------------------------------------------- the paper's equations and our notes
# The equations in matplotlib's mathtext (the paper's LaTeX, minus what mathtext lacks); the notes are ours.

EQUATIONS = {
    1: ([r"\mathrm{SCA}(Q_p, F_t) = \frac{1}{|\mathcal{V}_{\mathrm{hit}}|}"
         r"\sum_{i\in\mathcal{V}_{\mathrm{hit}}} \mathrm{DA}\!\left(Q_p,\mathcal{P}_p^i,F_t^i\right)"],
        "Every BEV cell stands for a vertical pillar of reference points. The points are projected into each "
        "camera; deformable attention samples the image features around the projections in every view the "
        "pillar hits, and the results are averaged over those views. A cell that no camera sees gets exactly "
        "zero. BEVFormer's rebatching computes only the queries that hit a camera."),
    2: ([r"Z_t = [B_{t-1}^{\mathrm{ego}},\, Q_t]",
         r"\Delta p_t,\, a_t = f_{\mathrm{tsa}}(Z_t)",
         r"\tilde{B}_t = \mathrm{MSDeformAttn}(Z_t,\, p+\Delta p_t,\, a_t)"],
        "BEVFormer's temporal self-attention, the baseline of the radar-enhanced one. The previous BEV is "
        "first warped into the current ego frame (B_{t-1}^ego, full SE(2) motion by grid sampling). Offsets "
        "and weights come from the queue [history, query]; one deformable attention runs per queue entry, and "
        "the two outputs are averaged: the code's fixed g_temp = 1/2."),
    3: ([r"\tilde{F}_t^{\mathrm{rad}} = F_t^{\mathrm{pill}} + \mathrm{Broadcast}\!\left(\mathrm{MLP}(c_t)\right)"],
        "Radar Doppler is relative to the moving ego vehicle. An MLP of the ego state c_t (velocity, "
        "acceleration, yaw rate) is added to every cell of the pillar map, so the encoder can read each "
        "return against the ego's own motion."),
    4: ([r"F_t^{\mathrm{rad}} = \tilde{F}_t^{\mathrm{rad}} + \psi\!\left(\mathrm{Proj}\!\left("
         r"\tilde{F}_t^{\mathrm{rad}}\right) \oplus P_{\mathrm{bev}}\right)"],
        "A residual, position-aware correction: project the radar map to fewer channels, concatenate the BEV "
        "positional encoding, let psi predict the correction. psi's last layer starts at zero, so the encoder "
        "starts as PointPillars plus Eq. (3)."),
    5: ([r"r_t^{(l)} = \mathrm{Linear}_{r}^{(l)}\!\left(F_t^{\mathrm{rad}}\right),\qquad "
         r"g_{t,q}^{(l)} = \sigma\!\left(\mathrm{Linear}_{q}^{(l)}\!\left(Q_t^{(l-1)}\right)\right)"],
        "Each layer projects the radar feature into the query space (r) and predicts, from the query itself, "
        "a per-channel gate g_q in (0, 1)."),
    6: ([r"\hat{Q}_t^{(l)} = Q_t^{(l-1)} + g_{t,q}^{(l)} \odot r_t^{(l)}"],
        "Radar priming: the gated radar feature is added to the query before the temporal attention. With "
        "radar_prime off the query passes unchanged (the standard TSA)."),
    7: ([r"Q_{t,p}^{(l)} = \hat{Q}_t^{(l)} + P_{\mathrm{bev}}"],
        "The primed query plus the learned positional encoding P_bev. This is what predicts the sampling "
        "offsets, the attention weights and the temporal gate, so radar steers where the attention looks."),
    8: ([r"g_{t,\mathrm{temp}}^{(l)} = \sigma\!\left(\phi_{\mathrm{temp}}^{(l)}(Q_{t,p}^{(l)})\right)"],
        "The temporal gate: a two-layer MLP on Q_p and a sigmoid, one value per query and channel."),
    9: ([r"O_{t,\mathrm{temp}}^{(l)} = g_{t,\mathrm{temp}}^{(l)} \odot O_{t,\mathrm{cur}}^{(l)} + "
         r"\left(1-g_{t,\mathrm{temp}}^{(l)}\right) \odot O_{t,\mathrm{hist}}^{(l)}"],
        "The gate mixes the two outputs of the temporal attention, current frame and history, where the "
        "standard TSA takes their mean."),
    10: ([r"Q_{t,\mathrm{tsa}}^{(l)} = \mathrm{LN}\!\left(\hat{Q}_t^{(l)} + \mathrm{Dropout}\!\left("
          r"\mathrm{Linear}_{o}^{(l)}\!\left(O_{t,\mathrm{temp}}^{(l)}\right)\right)\right)"],
         "Output projection, dropout and a residual onto the primed query, then LayerNorm. The norm is "
         "BEVFormer's first layer norm, held inside the TSA module."),
    11: ([r"O_{t,\mathrm{cam}}^{(l)} = \mathrm{SCA}^{(l)}\!\left(Q_{t,\mathrm{pre}}^{(l)}, F_t^{\mathrm{cam}}\right),"
          r"\qquad \Delta Q_{t,\mathrm{cam}}^{(l)} = W_{\mathrm{cam}}^{(l)} O_{t,\mathrm{cam}}^{(l)}"],
         "The camera innovation: SCA of Eq. (1) on the TSA output, then W_cam. No residual and no dropout "
         "here: MIG decides how much of it enters."),
    12: ([r"O_{t,\mathrm{rad}}^{(l)} = \mathrm{RCA}^{(l)}\!\left(Q_{t,\mathrm{pre}}^{(l)}, F_t^{\mathrm{rad}}\right),"
          r"\qquad \Delta Q_{t,\mathrm{rad}}^{(l)} = W_{\mathrm{rad}}^{(l)} O_{t,\mathrm{rad}}^{(l)}"],
         "The radar innovation: BEV-to-BEV deformable attention over F_rad, each query's reference point its "
         "own cell centre. Radar is already on the BEV plane, so there is no projection and no visibility "
         "mask."),
    13: ([r"g_{t,\mathrm{cam}}^{(l)} = \sigma\!\left(\phi_{\mathrm{cam}}^{(l)}(Q_{t,\mathrm{pre}}^{(l)})\right),"
          r"\qquad g_{t,\mathrm{rad}}^{(l)} = "
          r"\sigma\!\left(\phi_{\mathrm{rad}}^{(l)}(Q_{t,\mathrm{pre}}^{(l)})\right)"],
         "MIG's gates: one small MLP per modality, one sigmoid per channel group, broadcast inside the group. "
         "They are independent sigmoids, not a softmax: both modalities may be admitted, or neither."),
    14: ([r"Q_{t,\mathrm{rend}}^{(l)} = Q_{t,\mathrm{pre}}^{(l)} + g_{t,\mathrm{cam}}^{(l)} \odot "
          r"\Delta Q_{t,\mathrm{cam}}^{(l)} + g_{t,\mathrm{rad}}^{(l)} \odot \Delta Q_{t,\mathrm{rad}}^{(l)}"],
         "The rendered query keeps the pre-attention query and adds each modality's gated innovation."),
    15: ([r"Q_t^{(l)} = \mathrm{LN}\!\left(Q_{t,\mathrm{rend}}^{(l)} + \mathrm{FFN}^{(l)}\!\left("
          r"Q_{t,\mathrm{rend}}^{(l)}\right)\right)"],
         "A position-wise FFN with a residual and LayerNorm closes the layer. Its output is the next layer's "
         "input query; the last layer's is B_t^fused."),
    16: ([r"\hat{B}_{t+\tau} = \Psi_{\mathrm{pred}}\!\left(\mathcal{B}_{t+\tau-1},\, e_{\mathrm{ego}}\!\left("
          r"\Delta T_{t\rightarrow t+\tau}^{\mathrm{ego}}\right)\right),\quad \tau=1,\ldots,T_{\mathrm{fut}}"],
         "ViDAR's decoder rolls B_t^fused forward one future frame per step. The queries are a learned BEV "
         "embedding plus an MLP of the ego motion from t to t+tau; each layer is deformable self-attention "
         "over the queries and deformable cross-attention over the previous step's BEV."),
    17: ([r"\hat{O}_{t+\tau} \in \mathbb{R}^{H_{\mathrm{bev}} \times W_{\mathrm{bev}} \times Z}"],
         "One linear head turns every cell of each predicted BEV into Z height-bin occupancy logits, stored "
         "as (B, Z, H, W). tau = 0, the current frame, is an auxiliary target on B_t^fused."),
    18: ([r"\mathcal{L}_{\mathrm{pretrain}} = \sum_{\tau=0}^{T_{\mathrm{fut}}} w_{\tau}\left("
          r"\mathcal{L}_{\mathrm{occ}}^{(\tau)} + "
          r"\lambda_{\mathrm{dense}}\mathcal{L}_{\mathrm{dense}}^{(\tau)}\right)"],
         "For every frame tau = 0..T_fut: the sparse ray loss L_occ (cross-entropy of the LiDAR endpoint "
         "among the samples of its ray) plus lambda_dense times the dense loss, weighted by w_tau and summed."),
}

# Sections in the paper's order: (anchor, title, equations, what the section is about, in our words)
SECTIONS = [
    ("camera", "The camera branch and SCA", (1, 11),
     "Multi-view image features become BEV evidence by sampling along each cell's pillar in every camera."),
    ("radar", "The enhanced radar encoder", (3, 4),
     "PointPillars turns the radar sweeps into a BEV map F_rad on its own pillar grid; two small additions "
     "condition it on the ego motion and calibrate it against the BEV."),
    ("tsa", "Radar-enhanced temporal self-attention", (2, 5, 6, 7, 8, 9, 10),
     "The first stage of every encoder layer. Radar primes the query, the query attends over the ego-aligned "
     "history and itself, and a learned gate, not a mean, mixes the two."),
    ("mig", "RCA and the modality innovation gate", (12, 13, 14),
     "The second stage: camera and radar each propose an update to the query, and gates predicted from the "
     "query decide how much of each enters."),
    ("layer", "The encoder layer", (15,),
     "The layer chains the stages. Its marked lines are where each equation's module is called; the encoder "
     "stacks L such layers, each with its own weights."),
    ("decoder", "The future decoder", (16, 17),
     "Pretraining only: the fused BEV is rolled into the future and read out as occupancy."),
    ("loss", "The pretraining loss", (18,),
     "LiDAR supervises the predicted occupancy of the current frame and of every future frame."),
]

# The downstream heads, after the equations: (file, function or class, title, note, title words of differences)
HEADS = [
    ("heads/detect.py", "CenterHead", "3D detection",
     "A CenterPoint-style head on B_t^fused: a class heatmap and, per cell, the box regressions (sub-cell "
     "offset, height, log size, yaw as sin and cos, velocity) and attribute logits. e2e.CRISPDetector puts it "
     "on the backbone.", ("Detection evaluation", "The attribute head")),
    ("heads/detect.py", "decode", "Decoding the boxes",
     "Heatmap peaks (3x3 max-pool), top-k, then the regressions read at each peak become boxes in the ego "
     "frame, as the nuScenes metrics expect them.", ()),
    ("heads/track.py", "Tracker.step", "Tracking",
     "CenterPoint's greedy, velocity-compensated association with UniAD's track life cycle, frame by frame.",
     ("Tracking",)),
    ("heads/mapseg.py", "MapHead", "Online mapping",
     "One dense sigmoid map per map class on the downstream grid, scored by UniAD's map IoU.", ("Map head",)),
    ("heads/motion.py", "MotionHead.forward", "Motion forecasting",
     "MotionFormer in miniature: mode queries per agent, refined against the BEV and the map head's output.",
     ("Motion head",)),
    ("heads/occupancy.py", "OccHead.forward", "Future occupancy",
     "One future mask per tracked vehicle from the dot product of agent and pixel embeddings.",
     ("Occupancy head",)),
    ("heads/plan.py", "PlanHead.forward", "Planning",
     "An ego query and the driving command attend over the BEV and the agents and give six waypoints.",
     ("Planning head",)),
]

# Title words that tie a difference to an equation when the entry does not cite it by number
DIFFERENCE_WORDS = {1: ("SCA",), 2: ("standard TSA",), 3: ("radar encoder", "Radar fields"), 13: ("MIG",),
                    14: ("MIG",), 16: ("decoder",), 17: ("decoder",), 18: ("dense loss",)}
LONG_CODE = 45          # functions longer than this many lines are shown folded
MAX_TESTS = 3           # tests listed per equation


# --------------------------------------------------------------------------- equation references

_NUM = r"\(?(\d{1,2})\)?"
_ITEM = _NUM + r"(?:\s*[-\u2013]\s*" + _NUM + r")?"
_REF = re.compile(r"\bEqs?\.\s*" + _ITEM + r"(?:\s*(?:,|/|and)\s*" + _ITEM + r")*")
_ITEM_RE = re.compile(_ITEM)


def eq_refs(text):
    """The equation numbers cited in text, e.g. 'Eq. (5)-(10)', 'Eq. (1), (11)', 'Eq. 13-14' -> sorted list."""
    out = set()
    for m in _REF.finditer(text):
        for a, b in _ITEM_RE.findall(m.group(0)[m.group(0).index(".") + 1:]):
            a, b = int(a), int(b or a)
            if 1 <= a <= b <= N_EQUATIONS:
                out.update(range(a, b + 1))
    return sorted(out)


def runs(numbers):
    """Sorted integers as (first, last) runs of consecutive values: [5, 6, 7, 9] -> [(5, 7), (9, 9)]."""
    out = []
    for x in numbers:
        if out and x == out[-1][1] + 1:
            out[-1] = (out[-1][0], x)
        else:
            out.append((x, x))
    return out


def span(a, b):
    return str(a) if a == b else f"{a}\u2013{b}"


# --------------------------------------------------------------------------- reading the source

@dataclass
class Func:
    """A function or method (or, for the heads, a whole class) of one file, lines start..end (1-based)."""
    file: str
    qualname: str
    start: int
    end: int
    node: ast.AST
    cls: str = None
    doc_lines: list = field(default_factory=list)   # (line, text) of its docstring, and its class's for forward


@dataclass
class Citation:
    func: Func
    line: int                 # the line of the comment or docstring line
    eqs: list
    kind: str                 # "comment" or "doc"
    text: str
    marked: tuple = ()        # lines it marks (the comment's statement)
    role: str = "compute"     # or "call": the line calls a module or function that itself cites the equation


class Source:
    """One Python file: its lines, functions, classes, comments, tokens (for highlighting)."""

    def __init__(self, root, rel):
        self.rel = rel
        self.text = (root / rel).read_text()
        self.lines = self.text.splitlines()
        self.tree = ast.parse(self.text, rel)
        self.funcs, self.classes = [], {}
        for node in self.tree.body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                self.funcs.append(self._func(node, node.name))
            elif isinstance(node, ast.ClassDef):
                self.classes[node.name] = node
                for m in node.body:
                    if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        self.funcs.append(self._func(m, f"{node.name}.{m.name}", node))
        self._comments = None
        self.imported_modules = {a.asname or a.name for n in ast.walk(self.tree) if isinstance(n, ast.Import)
                                 for a in n.names}

    @property
    def comments(self):
        """[(line, text, standalone)] of every comment (tokenized on first use)."""
        if self._comments is None:
            self._comments = [(t.start[0], t.string, self.lines[t.start[0] - 1][:t.start[1]].strip() == "")
                              for t in tokenize.generate_tokens(io.StringIO(self.text).readline)
                              if t.type == tokenize.COMMENT]
        return self._comments

    def _func(self, node, qualname, cls=None):
        start = min([node.lineno] + [d.lineno for d in node.decorator_list])
        f = Func(self.rel, qualname, start, node.end_lineno, node, cls.name if cls else None)
        f.doc_lines = doc_lines(node)
        if cls is not None and node.name in ("forward", "__call__"):
            f.doc_lines += doc_lines(cls)
        return f

    def class_func(self, name):
        node = self.classes[name]
        start = min([node.lineno] + [d.lineno for d in node.decorator_list])
        return Func(self.rel, name, start, node.end_lineno, node, name, doc_lines(node))

    def func_at(self, line):
        return next((f for f in self.funcs if f.start <= line <= f.end), None)


def doc_lines(node):
    """(line number, text) of each line of a def's or class's docstring."""
    body = getattr(node, "body", [])
    if not body or not isinstance(body[0], ast.Expr) or not isinstance(getattr(body[0], "value", None), ast.Constant) \
            or not isinstance(body[0].value.value, str):
        return []
    first = body[0].value.lineno
    return [(first + i, s) for i, s in enumerate(body[0].value.value.splitlines())]


def statements(node):
    """Every statement under node, nested ones included."""
    return [n for n in ast.walk(node) if isinstance(n, ast.stmt)]


def simple_statement_at(func, line):
    """The innermost statement of func that holds `line` and has no body of its own."""
    best = None
    for s in statements(func.node):
        if s is func.node or hasattr(s, "body"):
            continue
        if s.lineno <= line <= s.end_lineno and \
                (best is None or s.end_lineno - s.lineno < best.end_lineno - best.lineno):
            best = s
    return best


def next_statement(func, line):
    """The first statement of func that starts after `line` (what a comment line above it speaks of)."""
    after = [s for s in statements(func.node) if s.lineno > line and s is not func.node]
    return min(after, key=lambda s: (s.lineno, -(s.end_lineno))) if after else None


class Codebase:
    """The model files, their citations of the equations, and the call graph needed to tell a line that
    computes an equation from a line that calls the module computing it."""

    def __init__(self, root):
        self.root = Path(root)
        self.rels = sorted(p.name for p in self.root.glob("*.py")) + \
            sorted(f"heads/{p.name}" for p in (self.root / "heads").glob("*.py"))
        # a file that never writes "Eq" cites nothing, and what it defines cites nothing: parsed only if shown
        self.files = {}
        for rel in self.rels:
            if "Eq" in (self.root / rel).read_text():
                self.files[rel] = Source(self.root, rel)
        self.by_name = {}                                   # top-level name -> [(file, kind)]
        for rel, src in self.files.items():
            for f in src.funcs:
                if f.cls is None:
                    self.by_name.setdefault(f.qualname, []).append((rel, "func"))
            for c in src.classes:
                self.by_name.setdefault(c, []).append((rel, "class"))
        self.citations = []
        for src in self.files.values():
            self._read_citations(src)
        self._cites = {}
        for c in self.citations:
            owner = (c.func.file, c.func.cls or c.func.qualname)
            self._cites.setdefault(owner, set()).update(c.eqs)
        for c in self.citations:
            c.role = self._role(c)

    def _read_citations(self, src):
        for line, text, standalone in (src.comments if "Eq" in src.text else ()):
            eqs = eq_refs(text)
            f = src.func_at(line)
            if not eqs or f is None:
                continue
            s = next_statement(f, line) if standalone else simple_statement_at(f, line)
            marked = (line,) + (tuple(range(s.lineno, s.end_lineno + 1)) if s is not None else ())
            self.citations.append(Citation(f, line, eqs, "comment", text, tuple(sorted(set(marked)))))
        for f in src.funcs:
            for line, text in f.doc_lines:
                eqs = eq_refs(text)
                if eqs:
                    self.citations.append(Citation(f, line, eqs, "doc", text.strip()))

    def owner_cites(self, owner, n):
        return n in self._cites.get(owner, ())

    def callees(self, func, node):
        """(file, class or function name) of what the calls in `node` reach, as far as names tell."""
        src = self.files[func.file]
        out = []
        for call in (n for n in ast.walk(node) if isinstance(n, ast.Call)):
            fn = call.func
            if isinstance(fn, ast.Name):
                out += self._resolve(fn.id, func.file)
            elif isinstance(fn, ast.Attribute) and isinstance(fn.value, ast.Name):
                if fn.value.id == "self" and func.cls:
                    out += self._self_attr(src, func.cls, fn.attr)
                elif fn.value.id in src.imported_modules:
                    out += self._resolve(fn.attr, func.file)
        return out

    def _resolve(self, name, here):
        hits = self.by_name.get(name, [])
        same = [(f, name) for f, _ in hits if f == here]
        return same or [(f, name) for f, _ in hits]

    def _self_attr(self, src, cls, attr):
        node = src.classes[cls]
        if any(isinstance(m, ast.FunctionDef) and m.name == attr for m in node.body):
            return [(src.rel, cls)] if attr != "forward" else []
        out = []
        for a in (n for n in ast.walk(node) if isinstance(n, ast.Assign)):
            if any(isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self"
                   and t.attr == attr for t in a.targets):
                for call in (n for n in ast.walk(a.value) if isinstance(n, ast.Call)):
                    name = call.func.id if isinstance(call.func, ast.Name) else \
                        call.func.attr if isinstance(call.func, ast.Attribute) else None
                    if name:
                        out += [(f, name) for f, kind in self.by_name.get(name, []) if kind == "class"]
        return out

    def _role(self, c):
        """A citation is a call site when what it calls cites the same equation itself."""
        if c.kind == "comment":
            nodes = [simple_statement_at(c.func, ln) or next_statement(c.func, ln) for ln in c.marked]
        else:
            nodes = [c.func.node]
        own = (c.func.file, c.func.cls or c.func.qualname)
        for node in filter(None, nodes):
            for callee in self.callees(c.func, node):
                if callee == own and c.kind == "comment":
                    continue
                if callee == own and c.func.cls:                       # self.method(): that method's citations
                    continue
                if any(self.owner_cites(callee, n) for n in c.eqs):
                    return "call"
        # a method whose docstring cites n but which calls a sibling method that computes it
        if c.kind == "doc" and c.func.cls:
            src = self.files[c.func.file]
            for call in (n for n in ast.walk(c.func.node) if isinstance(n, ast.Call)):
                fn = call.func
                if isinstance(fn, ast.Attribute) and isinstance(fn.value, ast.Name) and fn.value.id == "self":
                    sib = next((f for f in src.funcs if f.qualname == f"{c.func.cls}.{fn.attr}"), None)
                    if sib is not None and any(x.func is sib and x.kind == "comment" and set(x.eqs) & set(c.eqs)
                                               for x in self.citations):
                        return "call"
        return "compute"

    def cites(self, n, func=None):
        return [c for c in self.citations if n in c.eqs and (func is None or c.func is func)]

    def locate(self, n):
        """(primary function, other functions) that compute Eq. (n). Raises LookupError naming it."""
        rank = {f: i for i, f in enumerate(FILE_ORDER)}

        def key(f, kind):
            cs = [c for c in self.cites(n, f) if c.kind == kind and c.role == "compute"]
            return (len(cs), sum(1 / len(c.eqs) for c in cs), -rank.get(f.file, len(rank)), -f.start)

        funcs = {c.func.file + ":" + c.func.qualname: c.func for c in self.cites(n) if c.role == "compute"}
        funcs = list(funcs.values())
        by_comment = [f for f in funcs if key(f, "comment")[0]]
        by_doc = [f for f in funcs if f not in by_comment]
        if by_comment:
            primary = max(by_comment, key=lambda f: key(f, "comment"))
        elif by_doc:
            primary = max(by_doc, key=lambda f: key(f, "doc"))
        else:
            calls = ", ".join(f"{c.func.file}:{c.line}" for c in self.cites(n) if c.role == "call")
            raise LookupError(f"Eq. ({n}): no function of the model files (*.py, heads/*.py) computes it: no "
                              f"`Eq. ({n})` comment or docstring" + (f" but at call sites ({calls})" if calls else ""))
        # the others: in the primary's file or in the paper's files (not a program or the synthetic world)
        others = sorted((f for f in funcs if f is not primary and (f.file == primary.file or f.file in rank)),
                        key=lambda f: (rank.get(f.file, len(rank)), f.file, f.start))
        return primary, others

    def elsewhere(self, n):
        """The other functions whose comments or docstrings cite Eq. (n) as computing it, not shown in full
        (a program, the synthetic world, a fast path beside the plain one): "file:qualname" each."""
        primary, others = self.locate(n)
        shown = {(f.file, f.qualname) for f in [primary, *others]}
        return sorted({f"{c.func.file}:{c.func.qualname}" for c in self.cites(n) if c.role == "compute"
                       and (c.func.file, c.func.qualname) not in shown})

    def find(self, rel, qualname):
        if rel not in self.rels:
            raise LookupError(f"{rel}: no such model file")
        src = self.files.setdefault(rel, self.files.get(rel) or Source(self.root, rel))
        f = next((f for f in src.funcs if f.qualname == qualname), None)
        if f is None and qualname in src.classes:
            f = src.class_func(qualname)
        if f is None:
            raise LookupError(f"{rel}: no function or class {qualname}")
        return f


# --------------------------------------------------------------------------- tests

@dataclass
class Test:
    file: str
    name: str
    start: int
    end: int
    line: int                 # the def line
    doc: str
    section: str
    comments: list
    body: str

    @property
    def anchor(self):
        return f"test-{Path(self.file).stem}-{self.name}"


class Tests:
    """The test functions of tests/*.py and what each says it pins."""

    def __init__(self, root):
        self.root = Path(root)
        self.tests, self.table = {}, {}                     # (file, name) -> Test; (file, name) -> [eq lists]
        for p in sorted((self.root / "tests").glob("test_*.py")):
            rel = f"tests/{p.name}"
            text = p.read_text()
            tree = ast.parse(text, rel)
            lines = text.splitlines()
            # section headers ("# ---- ... ----" at column 0) and what follows a '#' on a line: enough to read
            # what a test says it pins (a '#' inside a string would only add words)
            headers = [(i, ln) for i, ln in enumerate(lines, 1) if re.match(r"#\s*-{3,}", ln)]
            comments = [(i, ln[ln.index("#"):]) for i, ln in enumerate(lines, 1) if "#" in ln]
            for node in tree.body:
                if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                    start = min([node.lineno] + [d.lineno for d in node.decorator_list])
                    section = next((h for ln, h in reversed(headers) if ln < start), "")
                    self.tests[(rel, node.name)] = Test(
                        rel, node.name, start, node.end_lineno, node.lineno, ast.get_docstring(node) or "", section,
                        [c for ln, c in comments if start <= ln <= node.end_lineno],
                        "\n".join(lines[start - 1:node.end_lineno]))
            self._read_table(rel, ast.get_docstring(tree) or "")

    def _read_table(self, rel, doc):
        """'Which test pins which equation' rows of a test module's docstring: indented lines that cite
        equations, followed by the tests named on them and on their continuation lines."""
        current = None
        for line in doc.splitlines():
            if not line.startswith("  "):
                current = None
                continue
            eqs = eq_refs(line)
            if eqs:
                current = eqs
            if current is None:
                continue
            for f, name in re.findall(r"(?:(test_\w+\.py)::)?(test_\w+)", line):
                key = (f"tests/{f}" if f else rel, name)
                self.table.setdefault(key, []).append(current)

    def for_equation(self, n, names):
        """Up to MAX_TESTS tests pinning Eq. (n), best first: those a test module's table names for it, then
        those whose docstring, section header or comments cite it, then those that use `names` (its code)."""
        scored = []
        for key, t in self.tests.items():
            s = 0.0
            for eqs in self.table.get(key, []):
                if n in eqs:
                    s = max(s, 4 + 1 / len(eqs))
            for text, w in [(t.doc, 3), (t.section, 2)] + [(c, 1) for c in t.comments]:
                eqs = eq_refs(text)
                if n in eqs:
                    s = max(s, w + 1 / len(eqs))
            if s == 0:
                for name in names:
                    if re.search(r"\b" + re.escape(name) + r"\b", t.body):
                        s = max(s, 0.5 + (name.lower() in t.name))
            if s > 0:
                scored.append((-s, t.file, t.start, t))
        scored.sort(key=lambda x: x[:3])
        return [t for s, *_, t in scored[:MAX_TESTS] if s < scored[0][0] + 1]

    def for_names(self, names):
        return self.for_equation(0, names)


# --------------------------------------------------------------------------- differences

def read_differences(root):
    """docs/differences.md as entries {id, title, lead, subs}: one per top-level bullet, sub-bullets apart."""
    out, cur = [], None
    for line in (Path(root) / "docs" / "differences.md").read_text().splitlines():
        if line.startswith("- "):
            m = re.match(r"- \*\*(.+?)\*\*", line)
            title = m.group(1).rstrip(":. ") if m else line[2:40]
            cur = {"title": title, "lead": line[2:], "subs": []}
            out.append(cur)
        elif cur is not None and re.match(r"\s{2,}- ", line):
            cur["subs"].append(line.strip()[2:])
        elif cur is not None and line.startswith("  ") and line.strip():
            if cur["subs"]:
                cur["subs"][-1] += " " + line.strip()
            else:
                cur["lead"] += " " + line.strip()
        elif not line.strip() or line.startswith("#"):
            cur = None if line.startswith("#") else cur
    seen = {}
    for d in out:
        slug = re.sub(r"[^a-z0-9]+", "-", d["title"].lower()).strip("-")
        seen[slug] = seen.get(slug, 0) + 1
        d["id"] = f"diff-{slug}" + (f"-{seen[slug]}" if seen[slug] > 1 else "")
    return out


def differences_for(diffs, n=None, words=()):
    """[(entry, the sub-bullets to show, or None for all)] that cite Eq. (n) or whose title holds one of words."""
    out = []
    for d in diffs:
        if (n is not None and n in eq_refs(d["lead"])) or any(w in d["title"] for w in words):
            out.append((d, None))
        elif n is not None:
            subs = [s for s in d["subs"] if n in eq_refs(s)]
            if subs:
                out.append((d, subs))
    return out


# --------------------------------------------------------------------------- highlighting (tokenize)

_BUILTINS = set(dir(builtins))


def highlight(text):
    """Per line of the Python source `text`, its HTML with spans for keywords, names, strings, numbers and
    comments (docstrings and comments that cite an equation apart)."""
    tree, lines = ast.parse(text), text.splitlines()
    docstrings = set()
    for node in [tree] + [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))]:
        for ln, _ in doc_lines(node):
            docstrings.add(ln)
    spans = {}                                           # line -> [(col0, col1, class)]
    prev = None
    for t in tokenize.generate_tokens(io.StringIO(text).readline):
        cls = None
        if t.type == tokenize.COMMENT:
            cls = "c-eq" if eq_refs(t.string) else "c"
        elif t.type == tokenize.STRING or t.type in {getattr(tokenize, k, -1) for k in
                                                      ("FSTRING_START", "FSTRING_MIDDLE", "FSTRING_END")}:
            cls = "d" if t.start[0] in docstrings else "s"
        elif t.type == tokenize.NUMBER:
            cls = "n"
        elif t.type == tokenize.NAME:
            if keyword.iskeyword(t.string):
                cls = "k"
            elif prev is not None and prev.type == tokenize.NAME and prev.string in ("def", "class"):
                cls = "f"
            elif t.string == "self":
                cls = "self"
            elif t.string in _BUILTINS:
                cls = "b"
        elif t.type == tokenize.OP and t.string == "@":
            cls = "k"
        if t.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.COMMENT):
            prev = t
        if cls is None:
            continue
        (r0, c0), (r1, c1) = t.start, t.end
        for r in range(r0, r1 + 1):
            a = c0 if r == r0 else 0
            b = c1 if r == r1 else len(lines[r - 1])
            spans.setdefault(r, []).append((a, b, cls))
    out = []
    for i, line in enumerate(lines, 1):
        parts, pos = [], 0
        for a, b, cls in sorted(spans.get(i, [])):
            if a < pos:
                continue
            parts.append(html.escape(line[pos:a]))
            parts.append(f'<span class="{cls}">{html.escape(line[a:b])}</span>')
            pos = b
        parts.append(html.escape(line[pos:]))
        out.append("".join(parts))
    return out


# --------------------------------------------------------------------------- shapes, as the code states them

_SHAPE = re.compile(r"\(([^()]*)\)")


def shapes_in(text):
    """The shape tuples in a comment or docstring line: '(B, N, C)', '(B*heads, d, Nq)', '(P,)'."""
    out = []
    for m in _SHAPE.finditer(text):
        items = [s.strip() for s in m.group(1).split(",")]
        if items and items[-1] == "" and len(items) == 2:
            items = items[:1]
        elif len(items) < 2 or not all(items):
            continue
        if all(re.fullmatch(r"[\w*+/|=>. -]+", s) and not re.search(r"[a-z]{3,} [A-Za-z]{2,}|Eq\.", s)
               for s in items) and any(re.match(r"[A-Z0-9]", s) for s in items):
            out.append(m.group(0))
    return out


_NOT_NAMES = set(keyword.kwlist) | {"of", "to", "on", "at", "by", "for", "from", "with", "the", "a", "an", "list",
                                     "dict", "tuple", "tensor", "tensors", "shape", "returns", "return", "then"}


def segment(lines, node):
    """The source text of an AST node (ast.get_source_segment without splitting the whole file again)."""
    if node.lineno == node.end_lineno:
        return lines[node.lineno - 1][node.col_offset:node.end_col_offset]
    return "\n".join([lines[node.lineno - 1][node.col_offset:]] + lines[node.lineno:node.end_lineno - 1]
                     + [lines[node.end_lineno - 1][:node.end_col_offset]])


def function_shapes(cb, func):
    """[(line, name, shape text)] of func: the arguments and results its docstring gives shapes for, then every
    statement whose comment states a shape (a comment line above a statement speaks of that statement)."""
    src = cb.files[func.file]
    rows = []
    for ln, text in func.doc_lines[:len(doc_lines(func.node))]:
        for m in re.finditer(r"([A-Za-z_][\w^{}\-]*)\s+(\([^()]*\))(\s*=\s*[^\s;,]+)?", text):
            if shapes_in(m.group(2)) and m.group(1).lower() not in _NOT_NAMES:
                rows.append((ln, m.group(1), m.group(2) + (m.group(3) or "")))
    for line, text, standalone in src.comments:
        if not func.start <= line <= func.end or not shapes_in(text):
            continue
        s = next_statement(func, line) if standalone else simple_statement_at(func, line)
        if s is None:
            continue
        if isinstance(s, ast.Assign):
            name = ", ".join(segment(src.lines, t) for t in s.targets)
        elif isinstance(s, (ast.AugAssign, ast.AnnAssign)):
            name = segment(src.lines, s.target)
        elif isinstance(s, ast.Return):
            name = "return"
        else:
            name = segment(src.lines, s).split("(")[0].strip()
        found = shapes_in(text)
        rows.append((s.lineno if standalone else line, name, (" \u2192 " if "->" in text else ", ").join(found)))
    return rows


# --------------------------------------------------------------------------- typesetting (mathtext -> SVG)

def typeset(lines, fontsize=15):
    """The equation's lines as one SVG data URI (glyphs as paths: no font is needed to view it)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    with matplotlib.rc_context({"mathtext.fontset": "cm", "svg.fonttype": "path", "svg.hashsalt": "crisp"}):
        step = 1.9 * fontsize / 72                          # inches between baselines
        height = 1 + step * len(lines)
        fig = Figure(figsize=(12, height))                  # every line inside the canvas, then cropped
        for i, s in enumerate(lines):
            fig.text(0.01, (0.5 + step * (len(lines) - 1 - i)) / height, f"${s}$", fontsize=fontsize,
                     ha="left", va="baseline")
        buf = io.BytesIO()
        fig.savefig(buf, format="svg", bbox_inches="tight", pad_inches=0.03, transparent=True,
                    metadata={"Date": None})
    # no metadata, no DOCTYPE (its DTD address is never fetched, but the page names nothing remote)
    svg = re.sub(r"<metadata>.*?</metadata>\s*|<!DOCTYPE[^>]*>\s*", "", buf.getvalue().decode(), flags=re.S)
    return "data:image/svg+xml;base64," + base64.b64encode(svg.encode()).decode()


# --------------------------------------------------------------------------- the page

CSS = """
:root { --ink: #1f2328; --muted: #59636e; --line: #d8dee4; --code-bg: #f6f8fa; --mark: #fff3bf;
        --mark-edge: #e8a800; --call: #e7f0ff; --call-edge: #5b8def; --accent: #7a3e9d; }
* { box-sizing: border-box; }
body { margin: 0; color: var(--ink); background: #fcfcfa; font: 16px/1.55 Charter, "Bitstream Charter",
       "Sitka Text", Cambria, "DejaVu Serif", Georgia, serif; }
header.top { padding: 28px 28px 18px; border-bottom: 1px solid var(--line); background: #fff; }
header.top h1 { margin: 0 0 6px; font-size: 30px; letter-spacing: -0.01em; }
header.top p { margin: 4px 0; max-width: 70em; color: var(--muted); }
nav.toc { display: flex; flex-wrap: wrap; gap: 6px 10px; margin-top: 12px; font: 14px/1.4 system-ui,
          -apple-system, "Segoe UI", "DejaVu Sans", sans-serif; }
nav.toc a { text-decoration: none; color: var(--ink); background: var(--code-bg); border: 1px solid var(--line);
            border-radius: 14px; padding: 3px 11px; }
nav.toc a span { color: var(--accent); }
.legend { font: 13px system-ui, "DejaVu Sans", sans-serif; color: var(--muted); margin-top: 10px; }
.legend i { display: inline-block; width: 12px; height: 12px; vertical-align: -1px; margin: 0 4px 0 10px; }
.legend i.m { background: var(--mark); border-left: 3px solid var(--mark-edge); }
.legend i.k { background: var(--call); border-left: 3px solid var(--call-edge); }
main { padding: 0 28px 60px; }
section.part > h2 { margin: 42px 0 4px; font-size: 24px; border-bottom: 2px solid var(--ink); padding-bottom: 4px; }
section.part > h2 small { font-size: 15px; color: var(--accent); font-weight: normal; margin-left: 10px; }
section.part > p.intro { margin: 6px 0 14px; color: var(--muted); max-width: 60em; }
.block { display: grid; grid-template-columns: minmax(300px, 31%) minmax(0, 1fr); gap: 0 24px;
         padding: 18px 0; border-top: 1px solid var(--line); }
.notes { min-width: 0; }
.eq { margin: 0 0 18px; padding: 12px 14px 10px; background: #fff; border: 1px solid var(--line);
      border-left: 4px solid var(--accent); border-radius: 4px; }
.eq h3 { margin: 0 0 6px; font: 600 14px system-ui, "DejaVu Sans", sans-serif; color: var(--accent); }
.eq h3 a { color: inherit; text-decoration: none; }
.eq img.math { display: block; max-width: 100%; height: auto; margin: 4px 0 8px; }
.eq p { margin: 6px 0; font-size: 15px; }
.meta { font: 13px/1.5 system-ui, "DejaVu Sans", sans-serif; color: var(--muted); margin: 6px 0 0; }
.meta b { color: var(--ink); font-weight: 600; }
.meta a { color: #0b62c4; }
.meta ul { margin: 2px 0; padding-left: 18px; overflow-wrap: anywhere; }
.diff { font: 13px/1.5 system-ui, "DejaVu Sans", sans-serif; background: #fbf7ff; border: 1px solid #e6d8f0;
        border-radius: 4px; padding: 6px 9px; margin: 8px 0 0; }
.diff summary { cursor: pointer; font-weight: 600; }
.diff ul { margin: 4px 0; padding-left: 18px; }
table.shapes { border-collapse: collapse; font: 12px/1.45 ui-monospace, SFMono-Regular, Menlo, Consolas,
               "DejaVu Sans Mono", monospace; margin: 6px 0 0; width: 100%; }
table.shapes td { padding: 1px 6px 1px 0; vertical-align: top; border-bottom: 1px dotted var(--line); }
table.shapes td.ln a { color: var(--muted); text-decoration: none; }
table.shapes tr.m td.nm { background: var(--mark); }
h4.shapes { margin: 14px 0 0; font: 600 13px system-ui, "DejaVu Sans", sans-serif; }
.code { min-width: 0; position: sticky; top: 8px; align-self: start; max-height: calc(100vh - 16px);
        overflow-y: auto; }
.codehead { font: 13px system-ui, "DejaVu Sans", sans-serif; color: var(--muted); margin: 0 0 4px; }
.codehead b { color: var(--ink); font-family: ui-monospace, Menlo, Consolas, "DejaVu Sans Mono", monospace; }
.codehead a { color: #0b62c4; }
.src { background: var(--code-bg); border: 1px solid var(--line); border-radius: 6px; overflow-x: auto;
       padding: 6px 0; font: 12.5px/1.5 ui-monospace, SFMono-Regular, Menlo, Consolas, "DejaVu Sans Mono", monospace; }
.src .l { display: grid; grid-template-columns: 3.6em 4.4em max-content; white-space: pre; padding-right: 12px; }
.src .l .no { color: #8c959f; text-align: right; padding-right: 10px; user-select: none; }
.src .l .tag { user-select: none; font: 600 10.5px/1.9 system-ui, "DejaVu Sans", sans-serif; white-space: nowrap;
               overflow: hidden; }
.src .l.gap .no { color: #8c959f; }
.src .l .tag a { color: #8a5a00; text-decoration: none; }
.src .l.m { background: var(--mark); box-shadow: inset 3px 0 var(--mark-edge); }
.src .l.k { background: var(--call); box-shadow: inset 3px 0 var(--call-edge); }
.src .l.k .tag a { color: #2458b8; }
.src .l:target { outline: 2px solid var(--accent); }
.src .k { color: #cf222e; } .src .f { color: #8250df; font-weight: 600; } .src .s { color: #0a3069; }
.src .d { color: #116329; } .src .n { color: #0550ae; } .src .c { color: #6e7781; font-style: italic; }
.src .c-eq { color: #953800; font-style: italic; font-weight: 600; } .src .b { color: #0550ae; }
.src .self { color: #953800; }
details.fold > summary { cursor: pointer; font: 13px system-ui, "DejaVu Sans", sans-serif; color: #0b62c4;
                         margin: 4px 0; }
.also { font: 13px/1.5 system-ui, "DejaVu Sans", sans-serif; color: var(--muted); }
.test { border-top: 1px solid var(--line); padding: 8px 0; }
.test > summary { cursor: pointer; font: 14px system-ui, "DejaVu Sans", sans-serif; }
.test > summary code { font-weight: 600; }
.test .run { font: 12px ui-monospace, Menlo, Consolas, "DejaVu Sans Mono", monospace; color: var(--muted); }
footer { padding: 20px 40px 40px; color: var(--muted); font: 13px system-ui, "DejaVu Sans", sans-serif; }
code { font-family: ui-monospace, SFMono-Regular, Menlo, Consolas, "DejaVu Sans Mono", monospace; font-size: 0.92em; }
@media (max-width: 1000px) { .block { grid-template-columns: minmax(0, 1fr); } main, header.top { padding-left: 16px;
                             padding-right: 16px; } }
"""


def md_inline(text, link):
    """The inline markdown of docs/differences.md: **bold**, `code`, [text](file.md)."""
    out, pos = [], 0
    for m in re.finditer(r"\*\*(.+?)\*\*|`([^`]+)`|\[([^\]]+)\]\(([^)\s]+)\)", text):
        out.append(html.escape(text[pos:m.start()]))
        if m.group(1) is not None:
            out.append(f"<b>{html.escape(m.group(1))}</b>")
        elif m.group(2) is not None:
            out.append(f"<code>{html.escape(m.group(2))}</code>")
        elif re.match(r"[a-z]+:|//", m.group(4)):
            out.append(html.escape(m.group(3)))                      # nothing remote on the page
        else:
            out.append(f'<a href="{html.escape(link("docs/" + m.group(4)))}">{html.escape(m.group(3))}</a>')
        pos = m.end()
    out.append(html.escape(text[pos:]))
    return "".join(out)


class Page:
    """The page over the source at `root`, to be written at `out` (links are relative to it). Every equation's
    code and tests are found first, so that a missing one stops the build before anything is drawn."""

    def __init__(self, root, out):
        self.root, self.out = Path(root), Path(out)
        self.cb = Codebase(self.root)
        self.tests = Tests(self.root)
        self.diffs = read_differences(self.root)
        covered = sorted(n for s in SECTIONS for n in s[2])
        if covered != list(range(1, N_EQUATIONS + 1)):
            raise LookupError(f"SECTIONS cover equations {covered}, expected 1-{N_EQUATIONS} once each")
        self.located, self.eq_tests = {}, {}
        for n in range(1, N_EQUATIONS + 1):
            self.located[n] = func = self.cb.locate(n)[0]
            names = [func.qualname.split(".")[0]] + ([func.qualname] if func.cls is None else [])
            self.eq_tests[n] = self.tests.for_equation(n, names)
            if not self.eq_tests[n]:
                raise LookupError(f"Eq. ({n}): no test in tests/*.py cites it or uses {', '.join(names)}")
        self.head_funcs, self.head_tests = [], []
        for rel, qualname, *_ in HEADS:
            self.head_funcs.append(self.cb.find(rel, qualname))
            self.head_tests.append(self.tests.for_names([qualname.split(".")[0]]))
            if not self.head_tests[-1]:
                raise LookupError(f"{rel}:{qualname}: no test in tests/*.py uses it")
        self.hl = {}
        self.used_tests = {}
        self.shown_diffs = set()
        self.shown_files = set()

    def link(self, rel):
        return os.path.relpath(self.root / rel, self.out.parent).replace(os.sep, "/")

    # ---- code
    def highlighted(self, rel):
        if rel not in self.hl:
            self.hl[rel] = highlight((self.root / rel).read_text())
        return self.hl[rel]

    def ranges(self, func, eqs=()):
        """The line ranges shown for func: the function, and above it its class's header and docstring when
        that docstring is all that states one of `eqs` (SCA, RCA: the formula is in the class docstring)."""
        if func.cls and any(not [c for c in self.cb.cites(n, func) if c.kind == "comment"] for n in eqs):
            node = self.cb.files[func.file].classes[func.cls]
            doc = doc_lines(node)
            if doc and doc[-1][0] < func.start:
                return [(node.lineno, doc[-1][0]), (func.start, func.end)]
        return [(func.start, func.end)]

    def marks(self, func, ranges):
        """{line: (equations it computes, equations whose module it calls)} over the shown ranges: comment
        citations, and docstring lines that state an equation the function computes."""
        shown = {ln for a, b in ranges for ln in range(a, b + 1)}
        out = {}
        for c in self.cb.citations:
            if c.func is not func or (c.kind == "doc" and c.role != "compute"):
                continue
            for ln in (c.marked if c.kind == "comment" else (c.line,)):
                if ln in shown:
                    out.setdefault(ln, (set(), set()))[0 if c.role == "compute" else 1].update(c.eqs)
        return out

    def code(self, func, bid, fold=None, eqs=()):
        hl = self.highlighted(func.file)
        self.shown_files.add(func.file)
        ranges = self.ranges(func, eqs)
        marks = self.marks(func, ranges)
        rows = []
        for i, (a, b) in enumerate(ranges):
            if i:
                rows.append('<div class="l gap"><span class="no">\u22ee</span></div>')
            for ln in range(a, b + 1):
                compute, call = marks.get(ln, (set(), set()))
                call = call - compute
                cls = "l m" if compute else "l k" if call else "l"
                eqs_here = sorted(compute | call)
                tag = " ".join(f'<a href="#eq-{lo}">({span(lo, hi)})</a>' for lo, hi in runs(eqs_here))
                attr = f' data-eqs="{" ".join(map(str, eqs_here))}"' if eqs_here else ""
                rows.append(f'<div class="{cls}" id="{bid}-L{ln}" data-file="{func.file}" data-line="{ln}"{attr}>'
                            f'<span class="no">{ln}</span><span class="tag">{tag}</span>'
                            f'<span class="t">{hl[ln - 1]}</span></div>')
        n_lines = sum(b - a + 1 for a, b in ranges)
        head = (f'<div class="codehead"><a href="{html.escape(self.link(func.file))}">{func.file}</a> \u00b7 '
                f'<b>{func.qualname}</b> \u00b7 lines {func.start}\u2013{func.end}</div>')
        body = f'<div class="src">{"".join(rows)}</div>'
        if (n_lines > LONG_CODE if fold is None else fold):
            return (f'{head}<details class="fold"><summary>show the {n_lines} lines of {func.qualname}</summary>'
                    f'{body}</details>')
        return head + body

    def marked_lines(self, func, n, bid, eqs=()):
        lines = sorted(ln for ln, (compute, _) in self.marks(func, self.ranges(func, eqs)).items() if n in compute)
        return ", ".join(f'<a class="code-ref" href="#{bid}-L{a}">{span(a, b)}</a>' for a, b in runs(lines))

    def shapes(self, func, bid):
        rows = function_shapes(self.cb, func)
        if not rows:
            return ""
        marked = {ln for c in self.cb.citations if c.func is func and c.kind == "comment" for ln in c.marked}
        trs = "".join(
            f'<tr class="{"m" if ln in marked else ""}"><td class="ln"><a href="#{bid}-L{ln}">{ln}</a></td>'
            f'<td class="nm">{html.escape(name)}</td><td>{html.escape(shape)}</td></tr>' for ln, name, shape in rows)
        return f'<h4 class="shapes">Shapes, as the code states them</h4><table class="shapes">{trs}</table>'

    def test_links(self, tests):
        for t in tests:
            self.used_tests[(t.file, t.name)] = t
        items = "".join(f'<li><a class="test-ref" href="#{t.anchor}"><code>{t.name}</code></a> '
                        f'({Path(t.file).name})</li>' for t in tests)
        return f'<div class="meta"><b>Pinned by</b><ul>{items}</ul></div>'

    def differences(self, found):
        out = []
        for d, subs in found:
            if d["id"] in self.shown_diffs and subs is None:
                out.append(f'<div class="diff">Differs: see <a href="#{d["id"]}">{md_inline(d["title"], self.link)}'
                           f'</a> above.</div>')
                continue
            first = d["id"] not in self.shown_diffs
            self.shown_diffs.add(d["id"])
            idattr = f' id="{d["id"]}"' if first else ""
            body = md_inline(d["lead"], self.link)
            items = d["subs"] if subs is None else subs
            lis = "".join(f"<li>{md_inline(s, self.link)}</li>" for s in items)
            size = len(d["lead"]) + sum(map(len, items))
            opn = " open" if size < 700 else ""
            out.append(f'<details class="diff"{idattr}{opn}><summary>Differs: {md_inline(d["title"], self.link)}'
                       f'</summary>{body}{"<ul>" + lis + "</ul>" if lis else ""}</details>')
        return "".join(out)

    # ---- equations
    def eq_card(self, n, func, bid, eqs):
        tex, note = EQUATIONS[n]
        tests = self.eq_tests[n]
        lines = self.marked_lines(func, n, bid, eqs)
        where = (f'<div class="meta"><b>Code</b> <code>{func.file}:{func.qualname}</code>'
                 + (f", lines {lines}" if lines else f', <a class="code-ref" href="#{bid}-L{func.start}">'
                                                     f'line {func.start}</a> (its docstring states it)') + "</div>")
        also = self.cb.elsewhere(n)
        if also:
            where += f'<div class="meta"><b>Also cited in</b> {", ".join(f"<code>{a}</code>" for a in also)}</div>'
        return (f'<div class="eq" id="eq-{n}" data-eq="{n}"><h3><a href="#eq-{n}">Eq. ({n})</a></h3>'
                f'<img class="math" src="{typeset(tex)}" alt="Eq. ({n}): {html.escape(" ; ".join(tex))}">'
                f'<p>{html.escape(note)}</p>{where}{self.test_links(tests)}'
                f'{self.differences(differences_for(self.diffs, n, DIFFERENCE_WORDS.get(n, ())))}</div>')

    def section(self, idx, anchor, title, eqs, intro):
        located = {n: self.cb.locate(n) for n in eqs}
        blocks, order = {}, []
        for n in eqs:
            primary = located[n][0]
            key = (primary.file, primary.qualname)
            if key not in blocks:
                blocks[key] = (primary, [])
                order.append(key)
            blocks[key][1].append(n)
        parts = []
        for bi, key in enumerate(order):
            func, ns = blocks[key]
            bid = f"s{idx}b{bi}"
            cards = "".join(self.eq_card(n, func, bid, ns) for n in ns)
            parts.append(f'<div class="block"><div class="notes">{cards}{self.shapes(func, bid)}</div>'
                         f'<div class="code">{self.code(func, bid, fold=False, eqs=ns)}</div></div>')
        others = []
        for n in eqs:
            for f in located[n][1]:
                if (f.file, f.qualname) not in {(o.file, o.qualname) for o, _ in others} and \
                        (f.file, f.qualname) not in blocks:
                    others.append((f, [m for m in eqs if f in located[m][1]]))
        for oi, (func, ns) in enumerate(others):
            bid = f"s{idx}x{oi}"
            doc = func.doc_lines[0][1].strip() if func.doc_lines else ""
            refs = ", ".join(f'<a href="#eq-{n}">Eq. ({n})</a>' for n in ns)
            cites = "".join(f'<br><a class="code-ref" href="#{bid}-L{c.line}">line {c.line}</a>: '
                            f'<code>{html.escape(c.text.lstrip("# "))}</code>'
                            for n in ns for c in self.cb.cites(n, func) if c.role == "compute" and c.kind == "comment")
            parts.append(f'<div class="block"><div class="notes"><div class="also"><b>Also for {refs}:</b> '
                         f'<code>{func.file}:{func.qualname}</code>, \u201c{html.escape(doc)}\u201d{cites}</div>'
                         f'{self.shapes(func, bid)}</div>'
                         f'<div class="code">{self.code(func, bid, eqs=ns)}</div></div>')
        chips = ", ".join(f"({n})" for n in eqs)
        return (f'<section class="part" id="sec-{anchor}"><h2>{idx}. {html.escape(title)}<small>Eq. {chips}</small>'
                f'</h2><p class="intro">{html.escape(intro)}</p>{"".join(parts)}</section>')

    def heads(self, idx):
        parts = []
        for bi, (rel, qualname, title, note, words) in enumerate(HEADS):
            func, tests = self.head_funcs[bi], self.head_tests[bi]
            bid = f"s{idx}b{bi}"
            parts.append(f'<div class="block"><div class="notes"><div class="eq head" id="head-{bi}">'
                         f'<h3>{html.escape(title)}</h3><p>{html.escape(note)}</p>'
                         f'<div class="meta"><b>Code</b> <code>{rel}:{qualname}</code></div>'
                         f'{self.test_links(tests)}{self.differences(differences_for(self.diffs, None, words))}</div>'
                         f'{self.shapes(func, bid)}</div><div class="code">{self.code(func, bid)}</div></div>')
        return (f'<section class="part" id="sec-heads"><h2>{idx}. Detection and the downstream heads</h2>'
                f'<p class="intro">The heads read B_t^fused and never import the backbone; e2e.py joins them, in '
                f'UniAD\'s order.</p>{"".join(parts)}</section>')

    def test_appendix(self):
        items = []
        for t in sorted(self.used_tests.values(), key=lambda t: (t.file, t.line)):
            rows = "".join(f'<div class="l"><span class="no">{t.start + i}</span><span class="tag"></span>'
                           f'<span class="t">{h}</span></div>' for i, h in enumerate(self.highlighted(t.file)
                                                                                     [t.start - 1:t.end]))
            # the anchor inside the fold: following a link to it opens the fold (fragment navigation)
            items.append(f'<details class="test"><summary><code>{t.name}</code> \u00b7 {t.file}, line {t.line}'
                         f'</summary><div class="test-body" id="{t.anchor}" data-file="{t.file}" data-line="{t.line}" '
                         f'data-name="{t.name}"><div class="run"><a class="test-file" href="'
                         f'{html.escape(self.link(t.file))}">{t.file}</a> \u00b7 python -m pytest -q {t.file}::{t.name}'
                         f'</div><div class="src">{rows}</div></div></details>')
        return (f'<section class="part" id="sec-tests"><h2>The tests that pin them</h2><p class="intro">Each '
                f'equation is checked against a naive transcription of its formula (float64, random weights, '
                f'non-square grids, batch &gt; 1) or against hand-computed values. Open one to read it.</p>'
                f'{"".join(items)}</section>')

    def commit(self):
        """HEAD, and whether the files the page shows differ from it (then the page is not HEAD's)."""
        try:
            head = subprocess.run(["git", "-C", str(self.root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                  text=True, check=True).stdout.strip()
            files = sorted(self.shown_files | {t.file for t in self.used_tests.values()}) + ["docs/differences.md"]
            dirty = subprocess.run(["git", "-C", str(self.root), "status", "--porcelain", "--"] + files,
                                   capture_output=True, text=True, check=True).stdout.strip()
            return head + (" with local changes" if dirty else "")
        except (OSError, subprocess.CalledProcessError):
            return "unknown"

    def render(self):
        sections = [self.section(i + 1, *s) for i, s in enumerate(SECTIONS)]
        sections.append(self.heads(len(SECTIONS) + 1))
        toc = "".join(f'<a href="#sec-{a}">{i + 1}. {html.escape(t)} <span>({", ".join(map(str, e))})</span></a>'
                      for i, (a, t, e, _) in enumerate(SECTIONS))
        toc += f'<a href="#sec-heads">{len(SECTIONS) + 1}. Downstream heads</a><a href="#sec-tests">Tests</a>'
        return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>CRISP, annotated: Eq. (1)-(18) beside the code</title><style>{CSS}</style></head>
<body><header class="top"><h1>CRISP, annotated</h1>
<p>Each equation of the paper, in the paper's order, beside the function that computes it. The code is this
repository's, read from the source when the page is built; the notes are ours. Click an equation tag in the
code to reach its note, a line number in a note to reach the code.</p>
<p>Built by <code>python docs/annotate.py</code> from commit <code>{html.escape(self.commit())}</code>.</p>
<div class="legend"><i class="m"></i>the line computes the equation <i class="k"></i>the line calls the module
that computes it</div>
<nav class="toc">{toc}</nav></header>
<main>{"".join(sections)}{self.test_appendix()}</main>
<footer>Equations typeset with matplotlib's mathtext; code highlighted with Python's tokenize; no script, no
font and no image is fetched. Differences from the paper and from BEVFormer, ViDAR and UniAD come from
<a href="{html.escape(self.link("docs/differences.md"))}">docs/differences.md</a>.</footer>
</body></html>
"""


def build(out=ROOT / "docs" / "annotated.html", root=ROOT):
    """Write the page to `out`; returns its path. Raises LookupError naming an equation it cannot place."""
    out = Path(out)
    text = Page(root, out).render()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return out


# --------------------------------------------------------------------------- the browser (optional)

def find_browser():
    """(chromium binary, chromedriver) or a string saying what is missing."""
    if importlib.util.find_spec("selenium") is None:
        return "selenium is not installed (pip install selenium)"
    browser = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome",
                                                   "google-chrome-stable"))), None)
    driver = shutil.which("chromedriver")
    if browser is None or driver is None:
        return "no Chromium / chromedriver on PATH (Debian: apt-get install chromium chromium-driver)"
    return browser, driver


MEASURE_JS = """
var canvas = document.createElement('canvas'), ctx = canvas.getContext('2d');
var eqs = Array.from(document.querySelectorAll('.eq[data-eq] img.math')).map(function (img) {
  var r = img.getBoundingClientRect(), ink = 0;
  canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.drawImage(img, 0, 0);
  var px = ctx.getImageData(0, 0, canvas.width || 1, canvas.height || 1).data;
  for (var i = 3; i < px.length; i += 4) if (px[i] > 0) ink++;
  return {eq: +img.closest('.eq').dataset.eq, complete: img.complete, natural: [img.naturalWidth, img.naturalHeight],
          box: [r.width, r.height], ink: ink / Math.max(1, px.length / 4)};
});
return {equations: eqs, fetched: performance.getEntriesByType('resource').map(function (e) { return e.name; })};
"""
# follow every link of the equation notes, as a click does: is its target then on screen (a fold opened)?
LINKS_JS = """
return Array.from(document.querySelectorAll('.eq[data-eq] a.code-ref, .eq[data-eq] a.test-ref')).map(function (a) {
  location.hash = a.getAttribute('href');
  var t = document.getElementById(location.hash.slice(1)), r = t ? t.getBoundingClientRect() : null;
  return {eq: +a.closest('.eq').dataset.eq, href: a.getAttribute('href'),
          shown: !!r && r.height > 0 && r.bottom > 0 && r.top < window.innerHeight};
});
"""


def screenshot(page, png, anchor="sec-tsa", size=(1440, 1000)):
    """Open `page` in headless Chromium, scroll to `anchor`, save a screenshot to `png`. Returns MEASURE_JS's
    {"equations": [{eq, complete, natural, box, ink}] per equation image (ink: the fraction of its pixels
    drawn), "fetched": what the page loaded, "links": [{eq, href, shown}] per link of the notes (LINKS_JS)}. Needs selenium and Chromium with its driver (find_browser)."""
    found = find_browser()
    if isinstance(found, str):
        raise RuntimeError(found)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = found[0]
    profile = tempfile.mkdtemp(prefix="annotate-chromium-")
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--disable-dev-shm-usage",
              f"--window-size={size[0]},{size[1]}", "--force-device-scale-factor=1", f"--user-data-dir={profile}"):
        opts.add_argument(a)
    drv = webdriver.Chrome(options=opts, service=Service(executable_path=found[1]))
    try:
        drv.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {"width": size[0], "height": size[1],
                                                                  "deviceScaleFactor": 1, "mobile": False})
        drv.get(Path(page).resolve().as_uri())
        drv.execute_async_script("var done = arguments[arguments.length - 1];"
                                 "Promise.all(Array.from(document.images).map(function (i) {"
                                 "  return i.decode().catch(function () {}); })).then(function () { done(); });")
        sizes = drv.execute_script(MEASURE_JS)
        if anchor:
            drv.execute_script("document.getElementById(arguments[0]).scrollIntoView(true);", anchor)
        drv.save_screenshot(str(png))
        sizes["links"] = drv.execute_script(LINKS_JS)
        return sizes
    finally:
        drv.quit()
        shutil.rmtree(profile, ignore_errors=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "annotated.html"), help="where the page goes")
    p.add_argument("--screenshot", nargs="?", const=str(ROOT / "docs" / "annotated.png"), default=None,
                   metavar="PNG", help="also save a headless-Chromium screenshot (default docs/annotated.png)")
    p.add_argument("--at", default="sec-tsa", help="the element the screenshot scrolls to (default sec-tsa)")
    args = p.parse_args(argv)
    try:
        out = build(args.out)
    except LookupError as e:
        sys.exit(f"annotate.py: {e}")
    print(f"wrote {out}")
    if args.screenshot:
        seen = screenshot(out, args.screenshot, args.at)
        eqs = seen["equations"]
        print(f"wrote {args.screenshot}: {len(eqs)} equation images, smallest "
              f"{min(e['box'][0] for e in eqs):.0f} x {min(e['box'][1] for e in eqs):.0f} px, least ink "
              f"{min(e['ink'] for e in eqs):.1%}; {len(seen['fetched'])} resources fetched")


if __name__ == "__main__":
    main()
