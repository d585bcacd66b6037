"""Writes docs/annotated.html: each of the paper's Eq. (1)-(18), typeset, beside the code that computes it.

    python docs/annotate.py                 # -> docs/annotated.html
    python docs/annotate.py --screenshot    # and docs/annotated.png (headless Chromium through selenium)

The page is read from the source every time it is built, so it follows the code. Each equation is found by
the `Eq. (n)` comments and docstrings of the model files (*.py at the root, heads/*.py): the function that
computes it is shown whole, highlighted, with the lines that cite it marked; the tests that pin it are found
in tests/*.py (by the equation number, else by the name of its code) and the differences in
docs/differences.md. An equation that no code computes, or that no test covers, stops the build with an
error naming it (docs/annotate_source.py reads the source; this file builds the page). The page is static
and self-contained: the equations are SVG data URIs typeset by matplotlib's mathtext, the code is
highlighted here with the standard `tokenize` module, and nothing is fetched when it is viewed. Imports the
standard library and matplotlib; selenium only for --screenshot.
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
from pathlib import Path

from annotate_source import (N_EQUATIONS, Codebase, Tests, differences_for, doc_lines, eq_refs, next_statement,
                             read_differences, runs, simple_statement_at, span)

ROOT = Path(__file__).resolve().parent.parent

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
