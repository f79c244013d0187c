"""Scene geometry shared by every task.

- `shapes`: the Drake shape of an object part, and the footed solid box (`solid_parts`).
- `table`: the table and floor, boxes welded to the world, the contact material.
- `fixtures`: open containers and flat panels on the table, and non-touching placement.
- `layout`: an episode's `Layout` of `PlacedObject`s, and the free bodies built from it.
- `visual_geometry`: visual geometry with both roles (meshcat and cameras), for textures.
- `meshes`: crease-aware normals for the robot converters.

A task (divla_drake/tasks) builds its scene from these; nothing here imports a task.
"""
