"""The engine <-> server link: the only thing both processes import."""
