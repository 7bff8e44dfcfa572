"""Tools for people: plots, screenshots, serve processes for benches and tests."""
