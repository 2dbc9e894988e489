"""The documentation stands alone: every relative link in the README and docs/ resolves (to a
file of the repository, and to a heading of it where the link names one), and every
repository path a doc names in backticks exists. Needs nothing but the checkout."""

import os
import re
import unicodedata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md"),
               ROOT / "benches" / "README.md", ROOT / "experiments" / "README.md"])
# Top-level folders whose paths docs cite as files of the repository (runs/, /tmp and the
# like are what commands write, not files the repository holds).
REPO_DIRS = ("crates/", "python/", "docs/", "benches/", "experiments/", "scripts/", "sweeps/",
             "configs/", "tests/", ".ci/")
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
TICKED = re.compile(r"`([^`\s]+)`")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lowercase, punctuation dropped, spaces to '-'."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    out = []
    for ch in text:
        if ch in (" ", "-"):
            out.append("-")
        elif ch.isalnum() or ch == "_" or unicodedata.category(ch).startswith("L"):
            out.append(ch)
    return "".join(out)


def anchors(md: Path) -> set:
    seen: dict = {}
    found = set()
    in_code = False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        if in_code or not line.startswith("#"):
            continue
        base = slug(line.lstrip("#"))
        n = seen.get(base, 0)
        seen[base] = n + 1
        found.add(base if n == 0 else f"{base}-{n}")
    return found


def prose(md: Path) -> str:
    """The doc without its fenced code blocks (commands there may name files they create)."""
    return re.sub(r"```.*?```", "", md.read_text(encoding="utf-8"), flags=re.S)


def test_every_relative_link_resolves_to_a_file_and_heading():
    bad = []
    for md in DOCS:
        for m in LINK.finditer(prose(md)):
            target = m.group(1) or m.group(2)
            if re.match(r"^[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (md.parent / path).resolve() if path else md
            where = f"{md.relative_to(ROOT)}: ({target})"
            if not dest.exists():
                bad.append(f"{where}: no file {path}")
            elif ROOT not in dest.parents and dest != ROOT:
                bad.append(f"{where}: outside the repository")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{where}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not bad, "\n".join(bad)


def test_no_doc_names_a_file_the_repository_does_not_hold():
    bad = []
    for md in DOCS:
        text = prose(md)
        for ref in ("../shared", "SPEC.md"):
            if ref in text:
                bad.append(f"{md.relative_to(ROOT)}: names {ref}, which is not in the repository")
        for m in TICKED.finditer(text):
            p = m.group(1).rstrip(".,:;)")
            if not p.startswith(REPO_DIRS) or any(c in p for c in "*<>{}|$"):
                continue
            path = p.split(":")[0].split("#")[0]
            if not (ROOT / path).exists():
                bad.append(f"{md.relative_to(ROOT)}: `{p}` does not exist")
    assert not bad, "\n".join(bad)


def test_the_slug_rule_matches_githubs():
    assert slug("The servo's spatial window (issue 22)") == "the-servos-spatial-window-issue-22"
    assert slug("`--config FILE.toml`") == "--config-filetoml"
    assert slug("Deep features: the paper's Table 1, in our world") == \
        "deep-features-the-papers-table-1-in-our-world"
    assert os.path.isdir(ROOT / "docs")
