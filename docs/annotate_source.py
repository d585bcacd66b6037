"""What docs/annotate.py's page shows, read from the source: each `Eq. (n)` citation in the model files and
the function that holds it (Codebase), the tests that pin each equation (Tests) and the entries of
docs/differences.md (read_differences). Imports the standard library only."""
import ast
import io
import re
import tokenize
from dataclasses import dataclass, field
from pathlib import Path

N_EQUATIONS = 18
# where a tie between two functions computing one equation goes: the paper's files first
FILE_ORDER = ("bev.py", "radar.py", "decoder.py", "losses.py", "crisp.py", "backbone.py")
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
