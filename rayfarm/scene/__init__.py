"""Scene input: meshes and materials, job specs, cameras and camera animation."""
