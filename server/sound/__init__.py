"""The bells' sound: the model, exports and survey (numpy, no I/O of its own)."""
