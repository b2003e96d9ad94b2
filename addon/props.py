"""The add-on's settings: one PropertyGroup on the scene (``scene.bathywarp``)."""

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

from ..core.settings import DEFAULTS

#: Paths may be relative to the .blend ("//"): Blender 5.0 and later want that said (4.2 knows no such option).
PATH = {"options": {"PATH_SUPPORTS_BLEND_RELATIVE"}} \
    if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties else {}

#: Settings that show a run's state, not the user's choices: the guard (.safety) leaves them as a run ended.
RUN_STATE = frozenset({"running", "progress", "status", "orient_status", "job_kind"})


def _water_presets(self, context):
    from ..core.presets import water_presets

    items = [(name, name.replace("-", " "), p.get("label", ""), k)
             for k, (name, p) in enumerate(sorted(water_presets().items()))]
    return items or [("none", "none", "", 0)]


def _on_ior_source(self, context) -> None:
    from .convert import refresh_ior

    refresh_ior(self)


def _on_shown_iteration(self, context) -> None:
    from .convert import show_iteration

    show_iteration(context.scene, self.shown_iteration)


def _on_colour_mode(self, context) -> None:
    from .convert import recolour_iterations

    recolour_iterations(context.scene)


def _on_pose_colour(self, context) -> None:
    from .convert import recolour_pose_changes

    recolour_pose_changes(context.scene)


def _on_water_level(self, context) -> None:
    from .convert import water_level_changed

    water_level_changed(context.scene, from_property=True)


class BATHYWARP_PG_iteration(bpy.types.PropertyGroup):
    """One finished iteration of the run, as listed in the panel."""

    iteration: IntProperty(name="Iteration")
    mean_change: FloatProperty(name="Mean change", unit="LENGTH", precision=4)
    mean_abs_change: FloatProperty(name="Mean |change|", unit="LENGTH", precision=4)
    rms_change: FloatProperty(name="RMS change", unit="LENGTH", precision=4)
    valid_share: FloatProperty(name="Coverage", subtype="FACTOR")
    rmse: FloatProperty(name="Seabed RMSE", unit="LENGTH", precision=4, default=-1.0)
    me: FloatProperty(name="Seabed ME", unit="LENGTH", precision=4)
    dsm_path: StringProperty(name="DSM", subtype="FILE_PATH", **PATH)


class BATHYWARP_PG_settings(bpy.types.PropertyGroup):
    # Block
    cameras_path: StringProperty(name="Cameras", subtype="FILE_PATH", **PATH,
                                 description="COLMAP model folder or Metashape camera XML")
    photos_dir: StringProperty(name="Photos", subtype="DIR_PATH", **PATH, description="Folder of the original photos")
    image_count: IntProperty(name="Photos")
    camera_count: IntProperty(name="Cameras")
    gsd: FloatProperty(name="GSD", unit="LENGTH", precision=4)
    origin: bpy.props.FloatVectorProperty(name="Origin", size=3, precision=3,
                                          description="Offset subtracted from the block's coordinates on import")
    crs: StringProperty(name="Block CRS", description="The imported block's CRS (its coordinates minus the origin "
                        "are the scene's)")
    working_crs: StringProperty(name="CRS", description="Working CRS for georeferenced inputs (a Metashape XML in "
                                "geocentric coordinates, an OpenDroneMap / OpenSfM reconstruction): EPSG code, WKT or "
                                "PROJ string; empty: the imported DSM's, else the chunk's when projected, else UTM")
    block_notes: StringProperty(name="Block notes", description="What the cameras' reader noticed, as JSON")
    # Orientation (Block panel): Orient Photos (SfM) and Refine Orientation Through Water; the command line's defaults
    positions_path: StringProperty(name="Positions", subtype="FILE_PATH", **PATH,
                                   description="Camera positions, CSV name,x,y,z[,sigma]: names relative to the "
                                   "photos folder, coordinates in the block's frame (metres, Z up)")
    calibration_path: StringProperty(name="Calibration", subtype="FILE_PATH", **PATH,
                                     description="Pre-calibrated camera held fixed (COLMAP model, cameras.txt / "
                                     "cameras.bin, Metashape XML); empty: self-calibrate (refraction biases it)")
    orient_refraction: BoolProperty(name="Adjust through water", default=True,
                                    description="After SfM, the refraction-aware adjustment at the Water panel's "
                                    "level and index")
    oriented_dir: StringProperty(name="Oriented model", subtype="DIR_PATH", **PATH, default="//bathywarp_oriented/",
                                 description="COLMAP model folder Orient Photos writes (replaced)")
    refined_dir: StringProperty(name="Refined model", subtype="DIR_PATH", **PATH, default="//bathywarp_refined/",
                                description="COLMAP model folder Refine Orientation Through Water writes (replaced)")
    position_sigma: FloatProperty(name="Position sigma", default=0.02, min=1e-4, unit="LENGTH", precision=3,
                                  description="Standard deviation of a camera position without its own sigma")
    pixel_sigma: FloatProperty(name="Pixel sigma", default=0.5, min=0.01, max=10.0, precision=2,
                               description="Standard deviation of a tie-point measurement (px)")
    matching: EnumProperty(name="Matching", default="auto", items=[
        ("auto", "Auto", "Exhaustive up to 40 photos, spatial above"),
        ("exhaustive", "Exhaustive", "Every pair of photos"),
        ("spatial", "Spatial", "Each photo with its nearest neighbours by position")])
    neighbours: IntProperty(name="Neighbours", default=20, min=1, max=200, description="Neighbours in spatial matching")
    max_features: IntProperty(name="Features", default=8192, min=64, max=65536, description="SIFT features per photo")
    feature_size: IntProperty(name="Feature size (px)", default=3200, min=320, max=20000,
                              description="Photos are scaled to this long side for SIFT (3200: a 20 MP photo at "
                              "about 7 MP)")
    orient_status: StringProperty(name="Orientation status")
    orient_report: StringProperty(name="Orientation report", description="The last orientation's report, as JSON")
    pose_colour_by: EnumProperty(name="Colour cameras by", update=_on_pose_colour, items=[
        ("rotation", "Rotation", "Each camera's rotation change, degrees"),
        ("centre", "Centre", "Each camera's centre shift, metres")])
    # DSM
    dsm_path: StringProperty(name="DSM", subtype="FILE_PATH", **PATH,
                             description="GeoTIFF, ESRI ASCII grid, PLY or XYZ")
    dsm_object: PointerProperty(name="DSM mesh", type=bpy.types.Object)
    dsm_band: IntProperty(name="Band", default=1, min=1, max=65535, description="GeoTIFF band to read (1-based)")
    dsm_crs: StringProperty(name="DSM CRS", description="The imported DSM's CRS")
    dsm_notes: StringProperty(name="DSM notes", description="What the DSM's reader noticed, as JSON")
    max_vertices: IntProperty(name="Max vertices", default=2_000_000, min=1000,
                              description="Decimate larger rasters to about this many vertices")
    # Water
    water_object: PointerProperty(name="Water plane", type=bpy.types.Object,
                                  description="Its Z is the water level: drag it in the viewport")
    water_level: FloatProperty(name="Water level", unit="LENGTH", precision=3, update=_on_water_level,
                               description="Height of the water surface in the block's local frame")
    water_point_id: StringProperty(name="Check point", description="Id of a check point on the waterline "
                                   "(from the Accuracy section's check point file)")
    shore_model: EnumProperty(name="Model", default="horizontal", items=[
        ("horizontal", "Horizontal", "z = c: a lake, the sea"),
        ("tilted", "Tilted", "z = a*x + b*y + c: a river reach (slope and direction)"),
        ("tin", "TIN", "The Delaunay triangulation of the points: a surface that bends")])
    shore_measured: BoolProperty(name="Measured heights", default=False,
                                 description="The points' Z are measured water levels (e.g. RTK), no DSM; else the "
                                 "heights come from the imported DSM on the land side of the line")
    water_fit: StringProperty(name="Water surface fit", description="The last shoreline fit, as JSON (the model "
                              "'bathywarp water-level --out' writes, in the block's frame)")
    ior_source: EnumProperty(name="Index from", update=_on_ior_source, items=[
        ("VALUE", "Value", "Type the refractive index"),
        ("WATER", "Salinity/temperature", "Quan & Fry (1995), Eq. 13 of Skarlatos & Agrafiotis (2018)"),
        ("PRESET", "Preset", "A named water from presets/water.json")])
    ior: FloatProperty(name="Refractive index", default=1.34, min=1.0, max=1.6, precision=4)
    salinity: FloatProperty(name="Salinity (PSU)", default=35.0, min=0.0, max=45.0, update=_on_ior_source)
    temperature: FloatProperty(name="Temperature (°C)", default=20.0, min=-2.0, max=40.0, update=_on_ior_source)
    wavelength: FloatProperty(name="Wavelength (nm)", default=550.0, min=380.0, max=750.0, update=_on_ior_source)
    preset: EnumProperty(name="Preset", items=_water_presets, update=_on_ior_source)
    # Correction
    mode: EnumProperty(name="Mode", default=DEFAULTS["mode"], items=[
        ("snell", "Snell (strict)", "Refract each ray and reproject the seabed point it reaches"),
        ("paper", "Paper (Eq. 12)", "Radial move by c_air/c_mixed, Skarlatos & Agrafiotis (2018)"),
        ("direct", "Direct", "Match the original photos once with refracted rays")])
    iterations: IntProperty(name="Iterations", default=DEFAULTS["iterations"], min=1, max=20)
    step: IntProperty(name="Grid step (px)", default=DEFAULTS["step"], min=2, max=256)
    relaxation: FloatProperty(name="Relaxation", default=DEFAULTS["relaxation"], min=0.5, max=2.0,
                              description="1: the paper's plain iteration; 1.5 converges in fewer iterations")
    tolerance: FloatProperty(name="Tolerance", unit="LENGTH", default=0.0, min=0.0, precision=4,
                             description="Stop when the mean absolute change falls below this (0: the GSD)")
    dsm_source: EnumProperty(name="DSM source", default=DEFAULTS["dsm_source"], items=[
        ("embedded", "Embedded matcher", "Bathywarp's own dense matcher builds every iteration's DSM"),
        ("external", "External", "Stop after each iteration's photos; rebuild the DSM elsewhere")])
    resume_with: StringProperty(name="External DSM", subtype="FILE_PATH", **PATH,
                                description="The DSM you built for the iteration the run waits for")
    out_dir: StringProperty(name="Run folder", subtype="DIR_PATH", **PATH, default="//bathywarp_run/")
    reorient: EnumProperty(name="Re-orient", default="auto", items=[
        ("auto", "Auto", "Retriangulate for poses Bathywarp estimated (Orient Photos, Refine Orientation, "
         "'bathywarp sfm' / 'reorient'), none for poses from elsewhere (as the command line)"),
        ("none", "None", "Use the poses as given"),
        ("ba", "Bundle adjustment", "Re-orient the photos through the water once, before iteration 0"),
        ("retriangulate", "Retriangulate", "Orient each iteration's corrected photos afresh")])
    reorient_positions: StringProperty(name="Positions", subtype="FILE_PATH", **PATH,
                                       description="With re-orientation: camera positions CSV name,x,y,z[,sigma] as "
                                       "the datum (block frame); empty: the cameras' own centres")
    scheduler: StringProperty(name="Scheduler", default="",
                              description="A running Dask scheduler (tcp://host:8786) to warp the photos and match "
                              "the pairs on, as `bathywarp correct --scheduler`; empty: threads here. Needs Dask "
                              "(pip install distributed) in Blender's Python; the photos and the run folder must be "
                              "on storage the workers share")
    water_source: EnumProperty(name="Water surface", default="level", items=[
        ("level", "Level", "The water level (the plane's Z): a horizontal surface"),
        ("fit", "Shoreline fit", "The Water panel's last Fit From Shoreline (horizontal, tilted or TIN)")])
    reference_path: StringProperty(name="Reference", subtype="FILE_PATH", **PATH,
                                   description="A true / surveyed surface to colour and report against")
    # Run state (set by the running job)
    running: BoolProperty(name="Running", default=False)
    progress: FloatProperty(name="Progress", subtype="PERCENTAGE", min=0.0, max=100.0, precision=0)
    status: StringProperty(name="Status")
    job_kind: StringProperty(name="Running job", description="What the running job is (correction, orientation)")
    # Iterations
    iterations_done: CollectionProperty(type=BATHYWARP_PG_iteration)
    iteration_index: IntProperty(name="Selected iteration")
    shown_iteration: IntProperty(name="Show iteration", min=0, update=_on_shown_iteration)
    colour_mode: EnumProperty(name="Colour by", update=_on_colour_mode, items=[
        ("height", "Height", "Height, submerged part tinted blue"),
        ("depth", "Depth", "Depth below the water"),
        ("change", "Change", "Difference against the previous iteration"),
        ("difference", "Difference", "Difference against the reference surface")])
    # Cross sections
    section_object: PointerProperty(name="Polyline", type=bpy.types.Object,
                                    description="A curve or mesh object drawn over the DSM")
    exaggeration: FloatProperty(name="Vertical exaggeration", default=5.0, min=1.0, max=100.0)
    section_spacing: FloatProperty(name="Sample spacing", unit="LENGTH", default=0.0, min=0.0,
                                   description="0: the DSM's cell size")
    section_png: StringProperty(name="Plot", subtype="FILE_PATH", **PATH, default="//cross_section.png")
    # Accuracy (check points, correction factor, report)
    checkpoints_path: StringProperty(name="Check points", subtype="FILE_PATH", **PATH, description="CSV: id, x, y, z")
    checkpoints_object: PointerProperty(name="Check point object", type=bpy.types.Object)
    cf_trials: IntProperty(name="Trials", default=1000, min=10, max=100000)
    cf_train_fraction: FloatProperty(name="Training share", default=0.5, min=0.1, max=0.9, subtype="FACTOR")
    cf_result: StringProperty(name="Calibration", description="The last calibration, as JSON")
    report_path: StringProperty(name="Report", subtype="FILE_PATH", **PATH, default="//bathywarp_report.html")
    # Export
    export_dir: StringProperty(name="Export to", subtype="DIR_PATH", **PATH, default="//bathywarp_export/")


CLASSES = (BATHYWARP_PG_iteration, BATHYWARP_PG_settings)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.bathywarp = PointerProperty(type=BATHYWARP_PG_settings)


def unregister() -> None:
    del bpy.types.Scene.bathywarp
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
