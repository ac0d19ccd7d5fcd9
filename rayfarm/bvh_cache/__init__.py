"""BVHs: SAH builders, the seed's flat depth-first layout, and the content-addressed cache."""
