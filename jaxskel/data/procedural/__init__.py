"""Procedural rigged creatures: seeded characters with an exact skeleton, a mesh and skin weights.

The paper trained on 3,193 artist-rigged characters that cannot be downloaded here; this module
makes stand-ins.  `generate(seed)` builds one character of one of `CATEGORIES` and is a pure
function of (seed, category, config): the same arguments give the same arrays and, through
`write_character`, byte-identical files (on one platform; see `ProceduralConfig`).

How a character is made
-----------------------
1. **Skeleton and parts.**  A category builder draws proportions, thickness profiles, bone counts
   and optional parts from ``np.random.default_rng([seed, category])`` and places joints (y up,
   facing +z, the character's left on +x).  Every piece of geometry is a *part* owned by one
   joint: a round cone (tapered capsule) along each bone, owned by the bone's parent joint (the
   joint whose rotation moves it); ellipsoids for heads, torsos, muscles, fins, ears and wing
   membranes; and, for robots, toys, eyes and horns, rigid closed meshes (rounded boxes,
   spheres, tubes) that stay separate components.  Paired parts are built for the left side and
   mirrored to x < 0; each side is shifted by a small random offset, its radii scaled by a small
   random factor and each of its joints jittered a little more (`ProceduralConfig.asymmetry`),
   and its joints are named ``NAME.L`` / ``NAME.R`` as artists do; centre joints lie exactly on
   x = 0.  End joints sit inside the tips, about 1.5 radii from the end.
2. **Surface.**  The implicit parts are smoothly unioned (polynomial smooth minimum, starting
   from the nearest part, with width ``blend`` × the thinner part's radius, so distant parts
   change nothing) into one signed distance field sampled on a grid of ``resolution`` cells
   along the longest side.  Sampling is hierarchical: 16³-node superblocks, then 4³-node blocks
   near the surface, each evaluated with only the parts that can reach it.  Parts thinner than
   ``min_radius_cells`` cells are thickened.  Marching cubes (scikit-image) gives a closed
   surface; quadric decimation (fast-simplification) brings it to the face budget (drawn
   log-uniformly in ``faces``, at least 70 faces a joint); the rare edges where decimation
   pinches two sheets together are split again, so every component is closed and
   edge-manifold.
3. **Remeshing.**  ``remesh="adaptive"`` (the default) mimics artists' edge loops: after
   Delaunay edge flips (which remove decimation slivers without moving vertices), faces within
   ``joint_zone`` limb radii (at most 40 % of the adjacent bones) of each articulated joint are
   split 1:4 by red-green refinement, the new vertices projected onto the implicit surface; the
   decimation budget is lowered so that the total stays near the target.  Edges near joints
   are then about two thirds as long as elsewhere.  ``remesh="uniform"`` skips the refinement
   and relaxes the mesh tangentially instead (tips kept), so density carries no joint cue.
4. **Skin weights.**  For each vertex of the implicit surface every part's distance d_i is
   computed; a part weighs ``(1 - (d_i - d_min) / tau)²`` (zero beyond tau), with tau =
   ``weight_blend`` × the smaller of the part's and the nearest part's radius, and only parts
   whose owner is the nearest part's owner, its parent or a child may weigh (so fingers, legs
   and a hanging arm do not bleed into their neighbours).  Part weights are summed per owner
   joint, smoothed twice over the mesh edges, cut to ``max_influences`` per vertex (weights
   under 0.01 dropped) and renormalised: the surface near a joint blends its two bones over
   about one limb radius, as linear blend skinning needs.  Rigid components are weighted 1 to
   their owner (a rigged horn blends between its two segments).
5. **Placement.**  The character is scaled to a typical size for its category (× 0.7–1.4),
   its lowest vertex moved to y = 0 and its z extent centred on 0 (x is left alone: the
   symmetry plane stays x = 0).

Granularity varies: fine parts (fingers, toes, ears, horns, tail tips, wing tips, antennae,
fins, beaks, eyes...) are absent, present as geometry only (weighted to the parent), or present
and rigged, at random (`fine_prob`, `fine_rigged_prob`); a character has end joints or not
(`end_joint_prob`); spine, neck, tail and finger bone counts are drawn.
``Character.meta["fine_parts"]`` records the choices and ``meta["bone_radius_p05"]`` the fifth
percentile of the bones' radii as a fraction of the longest side (a proxy of the paper's
granularity parameter, which is the fifth percentile of the shape diameter near the bones).

Game-character traits (`jaxskel.data.procedural.traits`, ``meta["traits"]``, drawn from their
own random stream at per-category rates): chibi proportions, wings on non-birds, branching
antlers, floating eyes / hands / feet (separate components with their joints inside), props
held in a hand (closed shells overlapping it, skinned to the hand or to one joint inside the
grip) and clothes (skirt, robe, cape, hood: open shells with weights copied from the nearest
body vertices).  ``meta["shells"]`` lists every shell other than the body with its vertex and
face ranges and whether it is closed; `closed_mesh` drops the open ones (the joints lie inside
the closed shells).

Modules: `config` (version, categories, `ProceduralConfig`), `parts` (vector maths, implicit
parts, rigid primitives), `builder` (`_Builder`, the collector every builder draws into),
`builders_body`, `wings`, `builders` and `builders_robot` (the body pieces and the category
builders), `traits` (game-character traits), `remesh` (marching cubes to a clean mesh),
`skin` (skin weights) and `generator` (`generate` and the other entry points).
"""

from __future__ import annotations

from jaxskel.data.procedural.config import (BLOB_RIGS, CATEGORIES, DEFAULT_CATEGORY_WEIGHTS,
                                            GENERATOR_VERSION, REMESH_MODES, ProceduralConfig)
from jaxskel.data.procedural.generator import (character_name, character_paths, closed_mesh,
                                               derive_seed, generate, generate_many,
                                               pick_category, sample_skeleton, sample_traits,
                                               winding_numbers, write_character)
from jaxskel.data.procedural.parts import _signed_volume
from jaxskel.data.procedural.remesh import _open_edges

__all__ = ["BLOB_RIGS", "CATEGORIES", "DEFAULT_CATEGORY_WEIGHTS", "GENERATOR_VERSION",
           "REMESH_MODES", "ProceduralConfig", "character_name", "character_paths",
           "closed_mesh", "derive_seed", "generate", "generate_many", "pick_category",
           "sample_skeleton", "sample_traits", "winding_numbers", "write_character"]
