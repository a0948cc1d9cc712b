"""Serving a policy over a websocket: the wire format, the batching server, the client."""
