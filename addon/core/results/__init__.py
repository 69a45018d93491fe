"""Results: the joints JSON, edits, metrics, and what is made of a fit (BVH, billboards, overlays, retargeting)."""
