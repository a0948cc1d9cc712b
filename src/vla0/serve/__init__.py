"""Serving a policy over a websocket: the wire format, where the server listens and who may connect
(hosts), the request checks, the batcher, the server, and the torch-free client."""
