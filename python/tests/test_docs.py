"""The documentation stands alone: every relative link in the README and docs/ resolves (to a
file of the repository, and to a heading of it where the link names one), and every
repository path a doc names in backticks exists; the README's examples cannot drift from the
code (its Rust block is a compiled example, its main-job Python block runs on a tiny run).
The last needs the wheel (which conftest imports for every test anyway)."""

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


# The README's Rust example is this file below its leading `//!` comment: `cargo test` and
# `cargo build --release --example readme_servo -p vs-dynamics` compile it, this test keeps
# the two texts equal.
RUST_EXAMPLE = ROOT / "crates" / "vs-dynamics" / "examples" / "readme_servo.rs"


def _readme_blocks(lang: str) -> list:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def test_the_readme_rust_example_is_the_compiled_example():
    blocks = _readme_blocks("rust")
    assert len(blocks) == 1, f"README.md has {len(blocks)} rust blocks, expected 1"
    lines = RUST_EXAMPLE.read_text(encoding="utf-8").splitlines(keepends=True)
    while lines and (lines[0].startswith("//!") or not lines[0].strip()):
        lines.pop(0)
    body = "".join(lines)
    assert blocks[0] == body, (
        f"README.md's rust block and {RUST_EXAMPLE.relative_to(ROOT)} (below its //! comment) "
        "differ: change both, then `cargo build --release --example readme_servo -p vs-dynamics`")


# The README's example of the main job's servo from Python, run as written but for two
# substitutions: its run directory is a tiny pixel run written here (the tiny model and a
# servo.json serving theta = 1 under the main job's servo), and, since that model is a pixel
# model, its deep-feature extractor becomes the pixel default (which needs no torch).
MAIN_JOB_RUN = 'vservo.load_servo("runs/main", '
MAIN_JOB_FEATURES = 'features=EfficientNetLite0("block2")'
MAIN_JOB_IMPORT = "from vservo.features import EfficientNetLite0\n"
MAIN_JOB_SPEC = {"mode": "clip", "window": 0.0625, "feedforward": 0.2}


def test_the_readme_main_job_python_example_runs_on_a_tiny_run(tmp_path, tiny_model, capsys):
    import json

    blocks = [b for b in _readme_blocks("python") if "load_servo" in b]
    assert len(blocks) == 1, "README.md has no (or more than one) python block with load_servo"
    code = blocks[0]
    for piece in (MAIN_JOB_RUN, MAIN_JOB_FEATURES, MAIN_JOB_IMPORT):
        assert piece in code, f"README's load_servo example no longer holds {piece!r}: update this test"
    # The feature class it names exists, and its layer is one the extractors offer (checked
    # without torch: the layer names are vs-features' list, which the Python side mirrors).
    features = ROOT / "python" / "vservo" / "features" / "__init__.py"
    assert "class EfficientNetLite0" in features.read_text(encoding="utf-8")
    layers = ROOT / "crates" / "vs-features" / "src" / "lib.rs"
    assert '"block2"' in layers.read_text(encoding="utf-8")
    # The main job's spec as its run directory records it (the README's comment says it).
    assert "mode clip, window 0.0625, feedforward 0.2" in code
    run = tmp_path / "main"
    run.mkdir()
    tiny_model.save(str(run / "model.safetensors"))
    servo = dict(MAIN_JOB_SPEC, theta=None)
    (run / "servo.json").write_text(json.dumps({
        "format": "vservo-servo-bundle", "version": 1, "model": "model.safetensors",
        "features": "pixels", "fingerprint": "pixels", "serve": "unweighted",
        "servos": {"unweighted": servo}}))
    code = (code.replace(MAIN_JOB_IMPORT, "")
                .replace(MAIN_JOB_RUN, f"vservo.load_servo({str(run)!r}, ")
                .replace(MAIN_JOB_FEATURES, "features=None"))
    exec(compile(code, "README.md (load_servo example)", "exec"), {})
    out = capsys.readouterr().out
    assert str(MAIN_JOB_SPEC) in out, out
