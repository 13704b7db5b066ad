"""The street-view simulator: cities (real OSM or procedural), a planar renderer, a GSV-like capture model
with a loopback Static API server, and pedestrian query sequences with GPS and odometry.

Modules: `city` (SimCity, load_region), `layouts`, `styles`, `textures`, `render` (Renderer, Render),
`appearance`, `occluders`, `capture` (StreetViewSim), `server` (serve_streetview, Faults), `gps`,
`odometry`, `sequences` (write_sequences), `showcase` (README pictures).
"""
