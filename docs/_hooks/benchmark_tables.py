"""MkDocs hook: the performance page shows benchmarks/README.md's latest results per benchmark.

benchmarks/README.md stays the single source. Each ``## `` section there is one benchmark; its
``### Results ...`` subsections are kept newest first. The line ``<!-- benchmarks:latest -->`` in
docs/performance.md is replaced by the README's opening paragraphs and script table, then, per
benchmark, its heading, its command block and the first (newest) ``### Results`` subsection. A
section without ``### Results`` subsections (one result, or not a script) is shown whole. The
development-session numbers in the results' headings ("(session 12)") are left out: they mean
nothing to a reader of the site, the dates say when.
"""

from __future__ import annotations

import pathlib
import re

MARKER = "<!-- benchmarks:latest -->"
_SESSION = re.compile(r",\s*session \d+|\s*\(session \d+\)", re.IGNORECASE)
SOURCE = pathlib.Path("benchmarks/README.md")


def _sections(text: str, level: int) -> tuple[str, list[tuple[str, str]]]:
    """Split markdown at headings of ``level`` (outside code fences): (preamble, [(heading, body)])."""
    prefix = "#" * level + " "
    preamble: list[str] = []
    out: list[tuple[str, list[str]]] = []
    fenced = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        if not fenced and line.startswith(prefix):
            out.append((line, []))
        elif out:
            out[-1][1].append(line)
        else:
            preamble.append(line)
    return "\n".join(preamble), [(h, "\n".join(b)) for h, b in out]


def latest_results(text: str) -> str:
    """The markdown that replaces MARKER: the newest results of every benchmark in ``text``."""
    preamble, benchmarks = _sections(text, 2)
    preamble = re.sub(r"(?m)^# .*\n?", "", preamble, count=1).strip()
    parts = [preamble] if preamble else []
    for heading, body in benchmarks:
        intro, subsections = _sections(body, 3)
        results = [(h, b) for h, b in subsections if h.startswith("### Results")]
        if not results:
            parts.append(f"{heading}\n\n{body.strip()}")
            continue
        command = re.search(r"(?ms)^```bash\n.*?^```", intro)
        latest = f"{_SESSION.sub('', results[0][0])}\n\n{results[0][1].strip()}"
        block = f"{heading}\n\n" + (command.group(0) + "\n\n" if command else "") + latest
        parts.append(block)
    return "\n\n".join(parts) + "\n"


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ARG001 (MkDocs' signature)
    if MARKER not in markdown:
        return markdown
    root = pathlib.Path(config["config_file_path"]).parent
    return markdown.replace(MARKER, latest_results((root / SOURCE).read_text(encoding="utf-8")))
