"""Serving a trained policy over openpi's websocket policy protocol (`collage serve`).

`protocol`: the msgpack + numpy wire format; `observation`: a received observation checked
against the policy; `metadata`: what the server sends on connect; `server`: the server;
`client`: a client for robots without openpi. See docs/deploy.md.
"""
