"""Music into the model: a MIDI file's notes placed on an instrument's clavier and made strokes.

Pure code that both processes may use (``tests/test_import_rules.py``): the web server maps a
file posted to a room (``POST /api/rooms/{room}/performances``) and the engine's command line
(``carillon engine --midi-file``) the file it plays, by the same rules. ``score.py``.
"""
