"""The web server process: the ASGI app, rooms, streams, REST, recordings, the 3D view."""
