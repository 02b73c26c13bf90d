"""The ground station: a live web monitor, a JSON API, commands, recording and replay.

    monitor.py    Monitor: the swarm's picture (agents, vehicles, metrics, alerts, commands); no I/O
    station.py    GroundStation: one bus feeding the monitor, commands sent through the bus API
    server.py     the web server (aiohttp): the page, GET /api/state, POST /api/command, /api/ws
    page/         the page: plain JavaScript and canvas, vendored, no build step
    telemetry.py  the vehicles' own MAVLink telemetry (PX4's GCS link, UDP 14550)
    recorder.py   MCAP recording of all swarm traffic with receive times; its tolerant reader
    replay.py     metrics/figures/summary from a recording; playing it into the monitor
    swarm_hook.py the monitor and recorder of a ``flockctl swarm`` run
    cli.py        ``flockctl gcs ...`` and ``flockctl replay``

docs/ground_station.md is the operator's guide.
"""
