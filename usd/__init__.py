"""USD assets of the project (Unitree Go2 articulation, pushable objects) and their generator.

``go2_params`` holds the Go2 parameter table, ``make_assets`` writes the ``.usda`` files.
"""
