"""lightrig benchmarks: run time against error, per stage, beside peers (importable as rig.benchmarks).

Every stage module exposes ``run(quick: bool) -> list[dict]`` returning rows with the keys
``stage, method, params, seconds, error, error_metric, peer`` (``peer`` is the peer's name, or None
for lightrig's own methods). ``lightrig bench`` collects them.
"""
