"""Global-local trees: the dynamic point map of one scan."""
