"""Wrappers for MuJoCo envs behind the bridge, named in a config's `wrappers`.

`expo_gym_mujoco:fast_render` makes off-screen rendering cheap on a CPU-only
machine (Mesa's llvmpipe through EGL or OSMesa). Measured on gym-hil's
PandaPickCube (two 128x128 cameras, a loaded 2-core machine): about 1000 ms
per step's two renders as shipped, 110 ms without shadows, 60 ms without
shadows and multisampling. Shadows are drawn from a 4096x4096 shadow map,
which software GL pays for in full on every frame.
"""


def fast_render(env):
    """Turns off shadows, reflections and multisampling in the env's mujoco.Renderer(s).

    The multisample count is read when a renderer's GL context is made, and
    envs such as gym-hil's make theirs in __init__, so each mujoco.Renderer
    found among the base env's attributes is closed and made again at the
    same size. Envs that render through gymnasium's MujocoRenderer instead
    are not covered: it keeps its viewers elsewhere.
    """
    import mujoco

    base = env.unwrapped
    model = getattr(base, "model", None) or getattr(base, "_model", None)
    if not isinstance(model, mujoco.MjModel):
        raise ValueError(f"fast_render: {type(base).__name__} has no MjModel at .model or ._model")
    model.vis.quality.offsamples = 0
    found = []
    for name, value in list(vars(base).items()):
        if isinstance(value, mujoco.Renderer):
            height, width = value.height, value.width
            value.close()
            renderer = mujoco.Renderer(model, height=height, width=width)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            setattr(base, name, renderer)
            found.append(name)
    if not found:
        raise ValueError(f"fast_render: {type(base).__name__} holds no mujoco.Renderer attribute")
    return env
