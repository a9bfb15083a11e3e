"""Every repository path that the README's commands use exists in a clone, or is made by a command
the README documents (before it is used): nothing a newcomer copies refers to files they cannot have."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

from models.recordings.data import rebuild_script, udacity_script

REPO = Path(__file__).resolve().parents[1]
TOP_DIRS = ("data", "checkpoints", "tests", "benchmarks", "docs", "models", "drive_server", "runs", "reports")
# --road-dir: benchmarks/heldout_drivers.py writes the road estimates it lacks there (a cache it makes)
OUTPUT_FLAGS = ("--out", "--sim-out", "--json", "--md", "--video", "--log-dir", "--road-dir")
PATH_RE = re.compile(r"^(?:%s)/" % "|".join(TOP_DIRS))


def readme_code_blocks(text: str) -> list[tuple[int, str]]:
    """(line number, text) of the README's code blocks: fenced, or indented by 4 spaces after a blank line."""
    lines = text.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            blocks.append((i + 1, "\n".join(lines[i + 1:j])))
            i = j + 1
        elif lines[i].startswith("    ") and lines[i].strip() and (i == 0 or not lines[i - 1].strip()):
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            blocks.append((i, "\n".join(line[4:] for line in lines[i:j])))
            i = j
        else:
            i += 1
    return blocks


def _commands(block: str) -> list[list[str]]:
    """The block's shell words, one list per command line (continuations joined, comments dropped)."""
    joined = block.replace("\\\n", " ")
    out = []
    for line in joined.splitlines():
        try:
            words = shlex.split(line, comments=True)
        except ValueError:          # e.g. an unbalanced quote in prose: not a command
            continue
        if words:
            out.append(words)
    return out


def _expand(word: str, env: dict) -> str:
    return re.sub(r"\$(\w+)|\$\{(\w+)\}", lambda m: env.get(m.group(1) or m.group(2), m.group(0)), word)


def _pattern(path: str) -> re.Pattern:
    """A made path with shell variables or globs in it, as a regex of the paths it stands for."""
    out = ""
    for part in re.split(r"(\$\w+|\$\{\w+\}|\*|\[[^\]]*\])", path):
        out += "[^/\\s]+" if part.startswith("$") else "[^/\\s]*" if part == "*" else \
            part if part.startswith("[") else re.escape(part)
    return re.compile(out)


def _script_outputs(script: str) -> list[str]:
    """Folders a data script writes: the last word of each `cp` and `subset SRC DEST` command."""
    made = []
    for line in script.splitlines():
        for cmd in line.split("&&"):
            try:
                words = shlex.split(cmd, comments=True)
            except ValueError:      # the script's PY=... line, cut at its '&&'
                continue
            if words[:1] == ["cp"]:
                made.append(words[-1].rstrip("/"))
            if "subset" in words:
                k = words.index("subset")
                made.append(words[k + 2])
    return made


def _analyse(text: str):
    """(used paths with their line, made paths/patterns, line of each made path's command)."""
    used, made = [], {}
    for line_no, block in readme_code_blocks(text):
        env = {}
        for words in _commands(block):
            if re.fullmatch(r"\w+=\S+", words[0]):
                k, v = words[0].split("=", 1)
                env[k] = v
            words = [_expand(w, env) for w in words]
            for k, w in enumerate(words):
                if k and words[k - 1] in OUTPUT_FLAGS:
                    made.setdefault(w.rstrip("/"), line_no)
                elif PATH_RE.match(w):
                    used.append((w, line_no))
            joined = " ".join(words)
            if "models.data sources" in joined and "--script" in words:
                script = udacity_script() if "--udacity" in words else rebuild_script()
                for out in _script_outputs(script):
                    made.setdefault(out, line_no)
            if words[:1] and words[-1] != "--help" and "-m" in words and "drive_server" in words:
                made.setdefault("runs", line_no)       # the drive server's run logs (default --log-dir runs)
    return used, made


def _made_by(path: str, made: dict) -> int | None:
    clean = path.rstrip("/")
    for out, line_no in made.items():
        if clean == out or clean.startswith(out + "/") or _pattern(out).fullmatch(clean) \
                or _pattern(out + "/*").match(clean):
            return line_no
    return None


def _exists_in_clone(path: str) -> bool:
    if any(c in path for c in "*[$<"):
        return False
    return (REPO / path.rstrip("/")).exists()


def missing_paths(text: str) -> list[str]:
    used, made = _analyse(text)
    problems = []
    for path, line_no in used:
        if path.startswith("data/") or path.startswith("runs/"):
            # data/ is git-ignored: it has to be made by a documented command, earlier in the README
            made_at = _made_by(path, made)
            if made_at is None:
                problems.append(f"README line {line_no}: {path} is not in a clone and no documented command makes it")
            elif made_at > line_no and not path.startswith("runs/"):
                problems.append(f"README line {line_no}: {path} is made only by a command further down "
                                f"(line {made_at})")
        elif not _exists_in_clone(path) and _made_by(path, made) is None:
            problems.append(f"README line {line_no}: {path} does not exist")
    return problems


def test_every_path_in_the_readme_commands_exists_or_is_made_first():
    text = (REPO / "README.md").read_text()
    used, _ = _analyse(text)
    assert any(p.startswith("data/udacity/") for p, _ in used)       # the check sees the data examples
    assert missing_paths(text) == []


def test_the_check_catches_a_missing_recording_and_a_late_data_command():
    good = "Install:\n\n    .venv/bin/python -m models.data sources --udacity --script > g.sh && bash g.sh\n\n" \
           "Train:\n\n    .venv/bin/python -m models.train --data data/udacity/lake_a --out my.pt\n"
    assert missing_paths(good) == []
    assert len(missing_paths(good.replace("lake_a", "lake_b"))) == 1
    late = good.split("Train:")[1] + "\n" + good.split("Train:")[0]
    assert "further down" in missing_paths(late)[0]
    assert "does not exist" in missing_paths("    .venv/bin/python -m drive_server --model checkpoints/nope.pt\n")[0]
