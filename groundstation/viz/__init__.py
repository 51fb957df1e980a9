"""Live view and recording of the fleet in Rerun.

`groundstation.viz.rerun_sink` is the only module of the project that imports ``rerun``; import
it directly (this package imports nothing, so that importing it stays cheap).
"""
