"""Operator tools that watch a cell from their own process, reading its store and control socket: the web
page (`web/`, `cell web`) and the Rerun viewer (`rerun_log`, `cell view --rerun`, `cell data view --rerun`).
Above the runtime, which imports none of them."""
