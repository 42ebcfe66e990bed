"""The pure core: the paper's mathematics, one agent's lockstep as a sans-I/O node, and the
centralised solvers built from them. No Zenoh, Rerun, msgpack, asyncio, threads, processes,
sockets, file formats or terminal I/O here (tests/test_layers.py checks the imports)."""
