"""Run inside Blender's Python (the ``bpy`` module): import a GLB with Blender's own glTF
importer and print what it created, one JSON line. Arguments: the GLB, the clip's frame rate
and a sample index k at which to report the skinned hand's world bounds."""

from __future__ import annotations

import json
import sys

import bpy  # type: ignore[import-not-found]


def fcurves(action: object) -> list[object]:
    """Every F-curve of an action: Blender 4.4+ keeps them in layers, strips and channel
    bags (slotted actions); earlier ones on the action itself."""
    if hasattr(action, "layers") and len(action.layers):
        out = []
        for layer in action.layers:
            for strip in layer.strips:
                for bag in getattr(strip, "channelbags", []):
                    out.extend(bag.fcurves)
        return out
    return list(action.fcurves)


def main() -> None:
    path, fps, k = sys.argv[-3], int(sys.argv[-2]), int(sys.argv[-1])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = fps
    bpy.ops.import_scene.gltf(filepath=path)
    arm = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    hand = bpy.data.objects["hand"]
    groups = [g.name for g in hand.vertex_groups]
    per_vertex = [sum(1 for g in v.groups if g.weight > 0.2) for v in hand.data.vertices]
    action = bpy.data.actions["grasp"]
    paths = sorted({fc.data_path for fc in fcurves(action)})
    start = action.frame_range[0]
    scene.frame_set(round(start) + k)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = hand.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    world = [tuple(evaluated.matrix_world @ v.co) for v in mesh.vertices]
    lo = [min(p[i] for p in world) for i in range(3)]
    hi = [max(p[i] for p in world) for i in range(3)]
    out = {
        "version": bpy.app.version_string,
        "armatures": [a.name for a in arm],
        "bones": [b.name for b in arm[0].data.bones] if arm else [],
        "modifiers": [(m.type, m.object.name if m.object else None) for m in hand.modifiers],
        "vertices": len(hand.data.vertices),
        "groups": groups,
        "blended_fraction": sum(1 for n in per_vertex if n >= 2) / len(per_vertex),
        "action": action.name,
        "paths": paths,
        "frame_range": list(action.frame_range),
        "bounds": [lo, hi],
    }
    print("RESULT " + json.dumps(out))


main()
