"""Small datasets that focal-prep makes itself, for tests and the README's demo."""
