"""Classic shading: split-sum, SSRT, radiance hints, env-map lighting controls."""
