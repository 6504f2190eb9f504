"""Per-patch kernels of the device-resident level-of-detail stage (`grass_sim.core.lod_device`):
the blade level and the patch lists of the switches and the billboards' spring-back, built on the
device with no host round trip.

Patches are those of the stage's patch index i (`lod_stage.PatchIndex`: grid patches on a wholly
resident field, resident patches on a lazily resident one), store[i] the resident patch holding
its blades. A list is two rows of `lists` (index, resident patch), its length counts[slot]; the
rows are filled with -1 before a step, and the billboard kernels idle on -1 (launched over the
rows' capacity). Lists are appended with an atomic counter, so in no fixed order: every listed
patch's result is its own.
"""

import warp as wp

wp.set_module_options({'enable_backward': False})

HOST_BLADE = 1
"""Bit of `host_bits`: the patch is at blade level whatever its blades do (the drawn level 0 or,
with `blades_near_vehicles`, near a vehicle): known on the host from the viewpoint and poses."""
HOST_BAND = 2
"""Bit of `host_bits`: the patch's billboard is drawn (billboard alpha > 0), so a drawn blade
patch that moved hands its billboard its blades (`LodStage.finish`)."""

LEAVE, ENTER, SPRING, MOVED = 0, 1, 2, 3
"""List slots: patches leaving blade level, entering it, billboards springing back, drawn blade
patches that moved (rows 2 slot and 2 slot + 1 of `lists`)."""


@wp.func
def _append(counts: wp.array(dtype=wp.int32), lists: wp.array2d(dtype=wp.int32), slot: int,
            i: int, s: int):
    k = wp.atomic_add(counts, slot, 1)
    lists[2 * slot, k] = i
    lists[2 * slot + 1, k] = s


@wp.kernel
def plan_blade_level(store: wp.array(dtype=wp.int32), host_bits: wp.array(dtype=wp.int32),
                     near_mode: int, unsettled: wp.array(dtype=wp.int32),
                     blade: wp.array(dtype=wp.int32), level: wp.array(dtype=wp.int32),
                     before: wp.array(dtype=wp.int32), bb_unsettled: wp.array(dtype=wp.int32),
                     counts: wp.array(dtype=wp.int32), lists: wp.array2d(dtype=wp.int32)):
    """One step's plan and `LodStage.begin`'s flags, one thread per patch i of the index.

    Blade level: the host bit, or (near_mode: `blades_near_vehicles`) the patch still moves
    (unsettled, per resident patch). Patches leaving it are listed in LEAVE (their billboard
    springs back if they did), those entering in ENTER (unsettled: the solver sums their
    flattened fraction again); a patch not at blade level is not unsettled (frozen). blade[i]
    and the solver's mask level[store[i]] take the new level, before[i] the unsettled flag the
    solver starts from (`LodStage.finish`)."""
    i = wp.tid()
    s = store[i]
    u = unsettled[s]
    b = host_bits[i] & HOST_BLADE
    if near_mode != 0 and u != 0:
        b = 1
    prev = blade[i]
    if prev != 0 and b == 0:
        _append(counts, lists, LEAVE, i, s)
        bb_unsettled[i] = wp.where(u != 0, 1, 0)
    if prev == 0 and b != 0:
        _append(counts, lists, ENTER, i, s)
        bb_unsettled[i] = 0
        u = 1
    if b == 0:
        u = 0
    unsettled[s] = u
    blade[i] = b
    level[s] = b
    before[i] = u


@wp.kernel
def list_springing(store: wp.array(dtype=wp.int32), blade: wp.array(dtype=wp.int32),
                   bb_unsettled: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
                   lists: wp.array2d(dtype=wp.int32)):
    """List in SPRING the billboard patches (not at blade level) whose tufts still spring
    back (`billboard_step` with no tuft pressed and no re-erection to take)."""
    i = wp.tid()
    if blade[i] == 0 and bb_unsettled[i] != 0:
        _append(counts, lists, SPRING, i, store[i])


@wp.kernel
def take_moving(patch_list: wp.array(dtype=wp.int32), moving: wp.array(dtype=wp.int32),
                bb_unsettled: wp.array(dtype=wp.int32)):
    """After `settle_tufts` over a list: each listed billboard springs back on while a tuft
    changed."""
    p = patch_list[wp.tid()]
    if p < 0:
        return
    bb_unsettled[p] = wp.where(moving[p] != 0, 1, 0)


@wp.kernel
def list_moved(store: wp.array(dtype=wp.int32), blade: wp.array(dtype=wp.int32),
               host_bits: wp.array(dtype=wp.int32), before: wp.array(dtype=wp.int32),
               unsettled: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32),
               lists: wp.array2d(dtype=wp.int32)):
    """List in MOVED the drawn blade patches (blade level, billboard drawn) whose blades moved
    in the step (unsettled before or after it): their billboards follow them (eqs. 15-18)."""
    i = wp.tid()
    s = store[i]
    if blade[i] != 0 and (host_bits[i] & HOST_BAND) != 0 and \
            (before[i] != 0 or unsettled[s] != 0):
        _append(counts, lists, MOVED, i, s)
