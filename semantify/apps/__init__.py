"""What users do with a trained bundle: web sliders, zero-shot image to shape, mesh export.

- :mod:`semantify.apps.export`: the mesh the sliders show, as OBJ/PLY/GLB plus a parameters JSON;
- :mod:`semantify.apps.image_to_shape`: score a photo against the bundle's descriptors, run the mapper;
- :mod:`semantify.apps.sliders`: the viser web app (one slider per descriptor, live mesh).

Nothing heavy is imported here; each module imports torch/viser/PIL inside its functions.
"""
