"""The conformance kit: run any implementation of the protocol over the golden vectors (SPEC.md §11).

``python -m egoguide.protocol.conformance --impl "CMD ..."`` starts CMD once and talks to it in JSON
lines on its stdin/stdout (README.md in this folder); ``python -m egoguide.protocol.conformance.adapter``
is the reference implementation behind that contract. ``run`` is the same from Python.
"""

from __future__ import annotations

from egoguide.protocol.conformance.runner import Result, run, vectors_dir

__all__ = ["Result", "run", "vectors_dir"]
