"""The farm across hosts: network namespaces on one machine (root only; skipped elsewhere)."""
