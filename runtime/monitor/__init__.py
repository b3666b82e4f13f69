"""Watching a running graph from outside: the graph client, the live state model, the web dashboard.

Everything here joins the network as a Zenoh client and knows nothing of traversability; domain
pictures come from views registered by other packages (see :mod:`runtime.monitor.views`).
"""
