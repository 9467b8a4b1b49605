"""End-to-end jobs composing pcgen and mvdeepsdf, with presets."""

__all__: list[str] = []
