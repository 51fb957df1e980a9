"""Offline analyses of the plant and its controllers: CoG steps, closed-loop stability, tuning.

Pure cores (no sockets, no clocks); plots are optional (matplotlib, Agg). The CLI glue is in
``cli`` (``loadlift analyze cog|stability``, ``loadlift tune``).
"""
