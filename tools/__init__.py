"""Developer tools that are not the product (kept out of the wheel): run from a checkout.

- ``python -m tools.soak``: a simulated surgery soak run of the console;
- ``python -m tools.console_benchmark``: benchmarks of the running console;
- ``python -m tools.page_benchmark``: the page in headless Chromium (heartbeat gaps, fps);
- ``python -m tools.engine_benchmark``: benchmarks of the servo engine;
- ``python -m tools.detector_benchmark``: the spot detector on independent frames;
- ``python -m tools.path_benchmark``: path following (cross-track, speed).
"""
