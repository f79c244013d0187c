"""Camera-side geometry and labels: rotations, projection, triangulation, object identities."""
