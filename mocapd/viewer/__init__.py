"""The browser viewer: the daemon's agents live in 3D in a web page (``mocapd view``).

- :mod:`~mocapd.viewer.outbox`: what waits for one browser, the newest frame per topic
  (a browser that reads slowly drops to the newest posture, never stalls the others);
- :mod:`~mocapd.viewer.bridge`: subscribes to the daemon's PUB stream (ZeroMQ), checks
  every frame with the protocol's decoder, keeps the latest skeleton of each agent for
  browsers that join late and hands every frame, unchanged, to each browser's outbox;
- :mod:`~mocapd.viewer.server`: the HTTP + WebSocket server (aiohttp) serving the page
  and ``/ws`` (msgpack frames as binary WebSocket messages), in its own thread for the
  demo or in the foreground for ``mocapd view``;
- ``static/``: the page (three.js and @msgpack/msgpack vendored in ``static/vendor``,
  versions in its ``VENDORED.md``: no CDN, works offline).

Imports the protocol room only (plus aiohttp, pyzmq): the viewer is a client of the
daemon like any application (``docs/viewer.md``).
"""
