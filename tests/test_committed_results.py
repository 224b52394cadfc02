"""Committed results name the checkpoint they were made with: a test fails when the shipped
checkpoint is no longer the one they name (a result gone stale is never silently shown)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from agent.inference import file_sha256
from agent.planners import DEFAULT_CHECKPOINT

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = file_sha256(DEFAULT_CHECKPOINT)

# result documents that state numbers of the shipped policy, each naming its sha256 (a prefix)
CURRENT = [ROOT / "agent" / "checkpoints" / "README.md", ROOT / "docs" / "buildings" / "README.md",
           ROOT / "docs" / "scaling" / "README.md", ROOT / "docs" / "sweep" / "table.md"]


@pytest.mark.parametrize("doc", CURRENT, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_committed_result_names_the_shipped_checkpoint(doc):
    text = doc.read_text()
    named = set(re.findall(r"\b[0-9a-f]{12,64}\b", text))
    assert any(SHIPPED.startswith(h) for h in named), (
        f"{doc.relative_to(ROOT)} names no prefix of the shipped checkpoint's sha256 {SHIPPED[:16]}: remake it "
        "with the shipped policy, or say which checkpoint it was made with")
