"""Pooling the finished rows of several result JSONs (``--merge TAG...`` of the experiment drivers).

Runs made in parallel, or in different sessions, each write their own ``PREFIX{TAG}.json``; a
report over all of them takes their rows when the settings that decide the numbers agree.
"""

from __future__ import annotations

import json
import os


def pool_rows(rows: list[dict], out: str, prefix: str, tags, settings: dict, keep, *,
              finished=lambda r: True, source_key: str | None = None) -> list[dict]:
    """``rows`` followed by the finished rows of ``out/PREFIX{tag}.json`` for each tag in order,
    the first row of a (scene, method) winning.  Raises SystemExit naming the tag and the keys
    when a JSON's settings differ from ``settings`` in any of ``keep``.  With ``source_key``,
    each pooled row records its tag there (the rows already in ``rows`` are left as they are)."""
    rows = list(rows)
    for tag in tags:
        with open(os.path.join(out, f"{prefix}{tag}.json")) as f:
            old = json.load(f)
        diff = [k for k in keep if old["settings"].get(k) != settings[k]]
        if diff:
            raise SystemExit(f"--merge {tag}: its settings differ in {', '.join(diff)}")
        for r in old["rows"]:
            if finished(r) and not any(q["scene"] == r["scene"] and q["method"] == r["method"] for q in rows):
                rows.append(dict(r, **{source_key: tag}) if source_key else r)
    return rows
