"""docs/annotate.py: the annotated page, checked as a reader sees it.

The page is built into a temporary folder by its command and read with html.parser: every equation 1-18 has its
typeset image, its marked code (the very lines of the source) and a working link to the tests that pin it, and
nothing on the page points at a remote resource. An equation that no code computes stops the build with its
name. The browser check opens the page in headless Chromium (selenium) and checks that every equation image is
drawn; it is skipped, saying why, where selenium or the browser is missing:

    pip install selenium; apt-get install chromium chromium-driver     # Debian / Ubuntu
    python -m pytest -q tests/test_annotate.py -k browser -rs
"""
import base64
import functools
import importlib.util
import re
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "docs" / "annotate.py"
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}
URL_ATTRS = {"src", "href", "srcset", "poster", "data", "action", "formaction", "background", "xlink:href"}


def load_annotate():
    spec = importlib.util.spec_from_file_location("annotate", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class Page(HTMLParser):
    """Every element as {tag, attrs, parent, text}; ids -> element; the text of each code line's source part."""

    def __init__(self, text):
        super().__init__()
        self.elements, self.ids, self.stack, self.styles = [], {}, [], []
        self.feed(text)
        self.close()

    def handle_starttag(self, tag, attrs):
        el = {"tag": tag, "attrs": dict(attrs), "parent": self.stack[-1] if self.stack else None, "text": [],
              "children": []}
        self.elements.append(el)
        if el["parent"] is not None:
            el["parent"]["children"].append(el)
        if "id" in el["attrs"]:
            assert el["attrs"]["id"] not in self.ids, f"duplicate id {el['attrs']['id']}"
            self.ids[el["attrs"]["id"]] = el
        if tag not in VOID:
            self.stack.append(el)

    def handle_endtag(self, tag):
        while self.stack:
            if self.stack.pop()["tag"] == tag:
                break

    def handle_data(self, data):
        for el in self.stack:
            el["text"].append(data)
        if self.stack and self.stack[-1]["tag"] == "style":
            self.styles.append(data)

    def descendants(self, el):
        for c in el["children"]:
            yield c
            yield from self.descendants(c)

    def find(self, tag=None, cls=None, within=None):
        return [e for e in (self.elements if within is None else self.descendants(within))
                if (tag is None or e["tag"] == tag) and (cls is None or cls in e["attrs"].get("class", "").split())]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    # one folder deeper than docs/ sits: the page's relative links must follow where it is written
    out = tmp_path_factory.mktemp("annotated") / "a" / "b" / "annotated.html"
    run = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return out, Page(out.read_text())


def target(page, href):
    assert href.startswith("#"), href
    assert href[1:] in page.ids, f"link {href} has no target on the page"
    return page.ids[href[1:]]


@functools.lru_cache(maxsize=None)
def source_lines(rel):
    return (ROOT / rel).read_text().splitlines()


def source_line(rel, line):
    return source_lines(rel)[int(line) - 1]


def test_every_equation_has_its_typeset_image_its_marked_code_and_its_tests(built):
    out, page = built
    for n in range(1, 19):
        card = page.ids.get(f"eq-{n}")
        assert card is not None and card["attrs"].get("data-eq") == str(n), f"Eq. ({n}) is not on the page"
        imgs = page.find("img", "math", card)
        assert len(imgs) == 1, f"Eq. ({n}): expected one equation image"
        src = imgs[0]["attrs"]["src"]
        assert src.startswith("data:image/svg+xml;base64,"), f"Eq. ({n}): not an inline SVG"
        svg = base64.b64decode(src.split(",", 1)[1]).decode()
        w, h = (float(re.search(rf'<svg[^>]*\b{k}="([\d.]+)pt"', svg).group(1)) for k in ("width", "height"))
        assert w > 20 and h > 5 and "<path" in svg, f"Eq. ({n}): empty SVG"
        # its code: every line link reaches a code line that is marked as computing Eq. (n)
        refs = page.find("a", "code-ref", card)
        assert refs, f"Eq. ({n}): no link to its code"
        for a in refs:
            line = target(page, a["attrs"]["href"])
            assert str(n) in line["attrs"].get("data-eqs", "").split(), f"Eq. ({n}): {a['attrs']['href']} unmarked"
            assert "m" in line["attrs"]["class"].split(), f"Eq. ({n}): {a['attrs']['href']} is not a computing line"
        # its tests: each link reaches the test on the page, which names a file and the line of its def
        tests = page.find("a", "test-ref", card)
        assert tests, f"Eq. ({n}): no link to a test"
        for a in tests:
            t = target(page, a["attrs"]["href"])
            rel, line, name = t["attrs"]["data-file"], t["attrs"]["data-line"], t["attrs"]["data-name"]
            assert source_line(rel, line).startswith(f"def {name}("), f"Eq. ({n}): {rel}:{line} is not {name}"
            files = page.find("a", "test-file", t)
            assert len(files) == 1
            assert (out.parent / files[0]["attrs"]["href"]).resolve() == (ROOT / rel).resolve()


def test_code_on_the_page_is_the_source_line_for_line(built):
    _, page = built
    lines = [e for e in page.find("div", "l") if "data-file" in e["attrs"]]
    assert len(lines) > 300
    for el in lines:
        text = "".join(page.find("span", "t", el)[0]["text"])
        assert text == source_line(el["attrs"]["data-file"], el["attrs"]["data-line"]), el["attrs"]["id"]
    # each section shows the code whose comments cite its equations (the layer calls the modules of the others)
    marked = {n for el in lines for n in el["attrs"].get("data-eqs", "").split()}
    assert marked == {str(n) for n in range(1, 19)}


def test_the_page_references_no_remote_resource(built):
    out, page = built
    remote = re.compile(r"^\s*([a-z][a-z0-9+.-]*:|//)", re.I)
    for el in page.elements:
        assert el["tag"] not in ("script", "link", "iframe", "object", "embed"), f"<{el['tag']}> on the page"
        for k, v in el["attrs"].items():
            if k in URL_ATTRS and v and remote.match(v):
                assert v.startswith("data:image/") and el["tag"] == "img", f"<{el['tag']} {k}={v[:60]}>"
            if k == "style":
                assert "url(" not in v
    css = "".join(page.styles)
    assert css and "@import" not in css and "url(" not in css and "@font-face" not in css
    for img in page.find("img"):
        svg = base64.b64decode(img["attrs"]["src"].split(",", 1)[1]).decode()
        assert "://" not in re.sub(r'\sxmlns(:\w+)?="[^"]*"', "", svg), "an equation image names a remote resource"
    # relative links reach files of the repository
    for a in page.find("a"):
        href = a["attrs"].get("href", "")
        if href and not href.startswith("#"):
            assert (out.parent / href).resolve().is_file(), href


def test_an_equation_no_code_computes_stops_the_build_naming_it(tmp_path):
    for rel in [p.relative_to(ROOT) for p in [*ROOT.glob("*.py"), *ROOT.glob("heads/*.py"), *ROOT.glob("tests/*.py")]] \
            + [Path("docs/differences.md"), Path("docs/annotate.py"), Path("docs/annotate_source.py")]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    eq_refs = load_annotate().eq_refs
    for f in [*tmp_path.glob("*.py"), *tmp_path.glob("heads/*.py")]:      # no model file cites Eq. (16) now
        text = re.sub(r"Eqs?\.\s*\(?16\)?(\s*-\s*\(?17\)?)?", "Eq. (17)", f.read_text())
        assert not any(16 in eq_refs(line) for line in text.splitlines()), f
        f.write_text(text)
    out = tmp_path / "docs" / "annotated.html"
    run = subprocess.run([sys.executable, str(tmp_path / "docs" / "annotate.py"), "--out", str(out)],
                         capture_output=True, text=True)
    assert run.returncode != 0 and "Eq. (16)" in run.stderr, run.stderr
    assert not out.exists()


def test_the_equations_render_in_a_headless_browser(built, tmp_path):
    annotate = load_annotate()
    found = annotate.find_browser()
    if isinstance(found, str):
        pytest.skip(f"browser check skipped: {found}")
    png = tmp_path / "annotated.png"
    seen = annotate.screenshot(built[0], png)
    eqs = seen["equations"]
    assert sorted(e["eq"] for e in eqs) == list(range(1, 19))
    for e in eqs:
        assert e["complete"] and min(e["natural"]) > 0, f"Eq. ({e['eq']}) did not load: {e}"
        assert min(e["box"]) > 8, f"Eq. ({e['eq']}) is drawn {e['box']} px"
        assert 0.01 < e["ink"] < 0.6, f"Eq. ({e['eq']}): {e['ink']:.1%} of its pixels drawn"
    assert not [u for u in seen["fetched"] if not u.startswith(("file:", "data:"))], seen["fetched"]
    # following a note's link brings its code line or its test (a closed fold, opened) on screen
    assert {x["eq"] for x in seen["links"]} == set(range(1, 19))
    assert not [x for x in seen["links"] if not x["shown"]]
    from PIL import Image
    with Image.open(png) as im:
        assert im.size == (1440, 1000)
        assert len(im.convert("RGB").getcolors(1 << 20) or ()) > 50        # text and code, not a blank page
