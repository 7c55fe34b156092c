"""Writing what the exporters and trainers make: whole files only, and nothing replaced before its checks pass.

``staged(out)`` is a temporary folder beside ``out`` that an exporter writes its graphs into and runs its checks
on; ``publish`` then renames each file into ``out`` (a failed check leaves ``out`` as it was). ``card_span`` and
``write_card_section`` replace one ``## `` section of a model card and keep the others; a replaced section's
history (its ``### The previous model ...`` subsections) is kept, and a section that described another model file
becomes the newest history entry, so shipping a model does not erase what the card said of the one before.
``torch_bytes`` is a checkpoint as bytes, for ``voloc.atomic.write_atomic``; ``read_checkpoint`` reads one back
or says plainly why not; ``check_options`` refuses a numeric option out of its range. ``TEST_SEQUENCES`` are the
benchmark's test twins.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import os
import re
import shutil
import tempfile
from pathlib import Path

from voloc.atomic import write_atomic

TEST_SEQUENCES = ("07", "10")  # the benchmark's test twins: never trained on, never used to choose a checkpoint
HISTORY_HEADING = "### The previous model"   # where a card section's kept history begins
_FILE_ROW = re.compile(r"^\| `(?P<name>[^`]+)` \| \d+ \| `(?P<sha>[0-9a-f]{64})` \|$", re.M)


@contextlib.contextmanager
def staged(out: Path):
    """A temporary folder beside ``out`` (so a rename moves its files into ``out``), removed afterwards."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".export", dir=out.resolve().parent))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def publish(tmp: Path, out: Path, names) -> list[Path]:
    """Rename ``tmp/<name>`` to ``out/<name>`` for each name, in order (the model card last, by the callers)."""
    moved = []
    for name in names:
        os.replace(tmp / name, out / name)
        moved.append(out / name)
    return moved


def card_span(text: str, heading: str) -> tuple[int, int]:
    """Where the section whose heading line starts with ``heading`` (e.g. ``## Aggregator``) lies in ``text``:
    (start, end), the end at the next ``## `` heading or the end of the text; (len, len) when there is none."""
    if text.startswith(heading):
        start = 0
    else:
        at = text.find("\n" + heading)
        if at < 0:
            return len(text), len(text)
        start = at + 1
    end = text.find("\n## ", start + 1)
    return start, len(text) if end < 0 else end + 1


def split_history(section: str) -> tuple[str, str]:
    """A card section cut where its history begins, at its first ``### The previous model`` heading: (its own text,
    its history, '' when it has none)."""
    at = section.find("\n" + HISTORY_HEADING)
    return (section, "") if at < 0 else (section[:at + 1], section[at + 1:])


def file_sha(section: str, name: str) -> str | None:
    """The SHA-256 that a card section's file table gives ``name`` (``| `name` | bytes | `sha` |``), or None."""
    return next((m["sha"] for m in _FILE_ROW.finditer(section) if m["name"] == name), None)


def as_history(own: str, today: str | None = None) -> str:
    """A replaced section's own text as a history entry: its ``## `` heading becomes ``### The previous model
    (exported D, replaced D)``, its own subheadings go one level down; the rest is kept word for word."""
    body = own.split("\n", 1)[1] if "\n" in own else ""
    exported = re.search(r"^Exported (\d{4}-\d{2}-\d{2})", body, re.M)
    when = (f"exported {exported[1]}, " if exported else "") + f"replaced {today or dt.date.today().isoformat()}"
    lines = ["#" + line if line.startswith("###") else line for line in body.splitlines()]
    return f"{HISTORY_HEADING} ({when})\n\n" + "\n".join(lines).strip("\n") + "\n"


def with_card_section(text: str, heading: str, section: str, append: bool = True, model_file: str | None = None,
                      history: bool = True) -> str:
    """The model card ``text`` with its ``heading`` section replaced by ``section``, every other section kept as it
    is. Without one: ``append`` puts it at the end, else before the first ``## `` section (or at the end).

    With ``history`` the old section's history follows the new text, and when ``model_file`` (e.g.
    ``aggregator.onnx``) has another SHA-256 in the old section's file table than in ``section``, the old section's
    own text goes first in it (``as_history``). ``history=False`` replaces the old section whole."""
    start, end = card_span(text, heading)
    if start < end:
        own, kept = split_history(text[start:end])
        entries = [section]
        if history and model_file and file_sha(own, model_file) not in (None, file_sha(section, model_file)):
            entries.append(as_history(own))
        if history and kept.strip():
            entries.append(kept)
        rest = text[end:]
        block = "\n\n".join(e.strip("\n") for e in entries)
        return text[:start] + block + "\n" + ("\n" + rest if rest else "")
    if append or "\n## " not in "\n" + text:
        return text.rstrip("\n") + "\n\n" + section
    first = ("\n" + text).index("\n## ")
    return text[:first] + section.rstrip("\n") + "\n\n" + text[first:]


def write_card_section(card: Path, heading: str, section: str, append: bool = True, dest: Path | None = None,
                       model_file: str | None = None, history: bool = True) -> str:
    """``with_card_section`` of the card file ``card`` (a new card: a title only), written to ``dest`` (default
    ``card``) through ``write_atomic``; returns the new text."""
    text = card.read_text() if card.is_file() else "# voloc models\n"
    new = with_card_section(text, heading, section, append, model_file=model_file, history=history)
    write_atomic(dest or card, [new.encode()])
    return new


def check_options(ap, args, rules: dict) -> None:
    """``ap.error`` naming the first option whose value breaks its rule. ``rules`` maps an ``args`` name to
    ``(integer, low, low_allowed[, high])`` as ``voloc.checks.check_number`` takes them (finite, >= low or > low,
    <= high); an option not given (None) passes, a list option (``nargs``) is checked item by item."""
    from voloc.checks import check_number
    from voloc.errors import SettingError

    for name, rule in rules.items():
        values = getattr(args, name)
        for value in values if isinstance(values, list) else [values]:
            if value is None:
                continue
            try:
                check_number(f"--{name.replace('_', '-')}", value, *rule)
            except SettingError as exc:
                ap.error(str(exc))


def read_checkpoint(path: Path, what: str, made_by: str, needs: tuple[str, ...]) -> dict:
    """A checkpoint that ``made_by`` (e.g. ``train_gpc.py``) writes, holding the keys ``needs``; else SystemExit
    naming ``what`` (the flag) and the file: missing, not something torch can read, or another script's."""
    import torch

    if not path.is_file():
        raise SystemExit(f"{what} {path}: no such file")
    try:
        state = torch.load(path, weights_only=False, map_location="cpu")
    except Exception as exc:   # pickle, zip or torch errors alike: not a checkpoint
        raise SystemExit(f"{what} {path}: not a torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or not set(needs) <= set(state):
        keys = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise SystemExit(f"{what} {path}: not a {made_by} checkpoint (needs {', '.join(needs)}; has {keys})")
    return state


def torch_bytes(obj) -> bytes:
    """``torch.save(obj)`` as bytes (a checkpoint goes to disk through ``write_atomic``)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()
