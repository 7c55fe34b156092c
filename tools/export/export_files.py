"""Writing what the exporters and trainers make: whole files only, and nothing replaced before its checks pass.

``staged(out)`` is a temporary folder beside ``out`` that an exporter writes its graphs into and runs its checks
on; ``publish`` then renames each file into ``out`` (a failed check leaves ``out`` as it was). ``card_span`` and
``write_card_section`` replace one ``## `` section of a model card and keep the others. ``torch_bytes`` is a
checkpoint as bytes, for ``voloc.atomic.write_atomic``. ``TEST_SEQUENCES`` are the benchmark's test twins.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import tempfile
from pathlib import Path

from voloc.atomic import write_atomic

TEST_SEQUENCES = ("07", "10")  # the benchmark's test twins: never trained on, never used to choose a checkpoint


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


def with_card_section(text: str, heading: str, section: str, append: bool = True) -> str:
    """The model card ``text`` with its ``heading`` section replaced by ``section``, every other section kept as it
    is. Without one: ``append`` puts it at the end, else before the first ``## `` section (or at the end)."""
    start, end = card_span(text, heading)
    if start < end:
        rest = text[end:]
        return text[:start] + section.rstrip("\n") + "\n" + ("\n" + rest if rest else "")
    if append or "\n## " not in "\n" + text:
        return text.rstrip("\n") + "\n\n" + section
    first = ("\n" + text).index("\n## ")
    return text[:first] + section.rstrip("\n") + "\n\n" + text[first:]


def write_card_section(card: Path, heading: str, section: str, append: bool = True, dest: Path | None = None) -> str:
    """``with_card_section`` of the card file ``card`` (a new card: a title only), written to ``dest`` (default
    ``card``) through ``write_atomic``; returns the new text."""
    text = card.read_text() if card.is_file() else "# voloc models\n"
    new = with_card_section(text, heading, section, append)
    write_atomic(dest or card, [new.encode()])
    return new


def torch_bytes(obj) -> bytes:
    """``torch.save(obj)`` as bytes (a checkpoint goes to disk through ``write_atomic``)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()
