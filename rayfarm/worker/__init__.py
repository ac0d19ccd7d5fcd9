"""The tile loop: claim, get scene and BVH, render, store, ack, heartbeat."""
