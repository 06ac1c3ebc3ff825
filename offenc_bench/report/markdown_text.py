"""Text that goes into a Markdown table cell or heading, made literal: a stranger's names (encoders, heads,
suites, files) can neither break the table (``|``) nor carry raw HTML into a page that renders Markdown (``<``)."""

from __future__ import annotations


def md_escape(text: object) -> str:
    """``text`` with ``|`` escaped and ``<`` written as ``&lt;``."""
    return str(text).replace("|", "\\|").replace("<", "&lt;")
