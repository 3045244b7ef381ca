"""Recorded traffic: highD and NGSIM readers into a ``Dataset``, and a ``Dataset`` written in highD's format."""
