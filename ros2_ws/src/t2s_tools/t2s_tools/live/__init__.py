"""Live view of a running stack over the Foxglove WebSocket protocol (:mod:`.bridge`)."""
