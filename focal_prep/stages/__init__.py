"""One module per pipeline stage. Each says what one unit computes; the engine runs them.

ingest -> annotate -> masks -> geometry, motion -> stats -> release
"""
