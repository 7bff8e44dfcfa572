"""The real-time engine process: the loop, inputs, MIDI in, its link client."""
