"""The pure math of the targets (SPEC.md sections 4-7): no I/O, no models, vectorised."""
