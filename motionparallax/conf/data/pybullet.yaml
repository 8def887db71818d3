# PyBullet scene (thesis section 3.3, in place of V-REP): a robot's left eye steps sideways in front of a
# textured bookshelf-like object and a textured wall; DIRECT mode, TinyRenderer, no display or GPU needed.
# The camera, sweep, object size, depths and wall depth are the task's (task.camera, task.baseline, ...).
source: pybullet
images: null            # folder of textures (PNG/JPEG/TIFF); null = the built-in procedural set
builtin_count: 8        # built-in textures = scenes; each (scene, depth) sweep is rendered once and cached
builtin_seed: 20150101
builtin_size: ${task.builtin_size}
eye_height: 0.6         # camera height above the floor (m); the object is centred at this height
near: 0.05              # clipping planes (m)
far: 20.0
object_thickness: 0.3   # the default object: a box this deep behind its textured front face
object_model: null      # your own object: a .urdf or .obj file (origin = centre of its front, facing −y)
object_scale: 1.0
light_ambient: 0.6      # TinyRenderer lighting, light from behind the camera, no shadows
light_diffuse: 0.4
cache_dir: null         # a folder to keep rendered sweeps in, shared by later runs and evaluations (null: memory only)
objects: null           # several boards before the background instead of the task's one object, e.g.
                        # [{size: [0.5, 0.6], x: 0.2, y: 0.0, depth: 1.2, texture: null}, ...]: size (w, h) m, centre x m right
                        # of the sweep's middle and y m above the eye, depth m (null: the sweep's depth), texture: image index
                        # (null: random). Used by the evaluation (multi-object sweeps, depth maps), not by training
