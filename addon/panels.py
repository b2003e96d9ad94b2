"""The Bathywarp tab of the 3D viewport's sidebar, in the order a surveyor works."""

import bpy


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Bathywarp"


class BATHYWARP_PT_block(_Panel, bpy.types.Panel):
    bl_label = "Block"
    bl_idname = "BATHYWARP_PT_block"

    def draw(self, context):
        s = context.scene.bathywarp
        col = self.layout.column()
        col.prop(s, "cameras_path")
        col.prop(s, "photos_dir")
        col.prop(s, "working_crs")
        col.operator("bathywarp.import_cameras", icon="OUTLINER_OB_CAMERA")
        from .convert import block_lines

        lines = block_lines(s)
        if lines:
            box = col.box()
            for line in lines:
                box.label(text=line)
        _draw_orientation(col, s)


def _draw_job(col, s, kind: str, status: str, operators) -> None:
    """While this kind of job runs (the correction's is the default), its progress and Cancel; else its operators
    and its last status."""
    if s.running and (s.job_kind == "orientation") == (kind == "orientation"):
        col.progress(factor=s.progress / 100.0, text=getattr(s, status))
        col.operator("bathywarp.cancel_correction", icon="CANCEL")
        return
    for idname, icon in operators:
        col.operator(idname, icon=icon)
    if getattr(s, status):
        col.label(text=getattr(s, status))


def _draw_orientation(col, s) -> None:
    """Orient Photos (SfM) and Refine Orientation Through Water, their progress and their report."""
    import json

    from .convert import REPORT_TEXT, orientation_lines

    col.separator()
    col.label(text="Orientation through water (Water panel: level, index)")
    col.prop(s, "positions_path")
    col.prop(s, "calibration_path")
    col.prop(s, "orient_refraction")
    row = col.row(align=True)
    row.prop(s, "matching", text="")
    row.prop(s, "max_features")
    row = col.row(align=True)
    row.prop(s, "feature_size")
    if s.matching == "spatial":
        row.prop(s, "neighbours")
    row = col.row(align=True)
    row.prop(s, "position_sigma")
    row.prop(s, "pixel_sigma")
    col.prop(s, "oriented_dir")
    col.prop(s, "refined_dir")
    _draw_job(col, s, "orientation", "orient_status", (("bathywarp.orient_photos", "CON_CAMERASOLVER"),
                                                       ("bathywarp.refine_orientation", "MOD_OCEAN")))
    if s.orient_report:
        report = json.loads(s.orient_report)
        box = col.box()
        for line in orientation_lines(report)[:12]:
            box.label(text=line)
        if "largest" in report:
            box.prop(s, "pose_colour_by", expand=True)
        box.label(text=f"per camera: the text {REPORT_TEXT!r}")


class BATHYWARP_PT_dsm(_Panel, bpy.types.Panel):
    bl_label = "DSM"
    bl_idname = "BATHYWARP_PT_dsm"

    def draw(self, context):
        s = context.scene.bathywarp
        col = self.layout.column()
        col.prop(s, "dsm_path")
        row = col.row(align=True)
        row.prop(s, "max_vertices")
        row.prop(s, "dsm_band")
        col.operator("bathywarp.import_dsm", icon="MESH_GRID")
        from .convert import dsm_lines

        lines = dsm_lines(s)
        if lines:
            box = col.box()
            for line in lines:
                box.label(text=line)


class BATHYWARP_PT_water(_Panel, bpy.types.Panel):
    bl_label = "Water"
    bl_idname = "BATHYWARP_PT_water"

    def draw(self, context):
        s = context.scene.bathywarp
        col = self.layout.column()
        row = col.row(align=True)
        row.prop(s, "water_object", text="")
        row.operator("bathywarp.add_water_plane", text="", icon="ADD")
        col.prop(s, "water_level")
        row = col.row(align=True)
        op = row.operator("bathywarp.set_water_level", text="From Selected Vertices")
        op.source = "SELECTED"
        if s.checkpoints_path:
            row = col.row(align=True)
            row.prop(s, "water_point_id", text="")
            op = row.operator("bathywarp.set_water_level", text="From Check Point")
            op.source = "CHECKPOINT"
            op.checkpoints = s.checkpoints_path
            op.point_id = s.water_point_id
        col.separator()
        col.label(text="Shoreline: a curve drawn on it, or selected vertices")
        row = col.row(align=True)
        row.prop(s, "shore_model", text="")
        row.prop(s, "shore_measured")
        col.operator("bathywarp.fit_shoreline", icon="MOD_OCEAN")
        if s.water_fit:
            import json

            from .convert import SHORE_RESIDUALS, water_fit_lines

            box = col.box()
            for line in water_fit_lines(json.loads(s.water_fit)):
                box.label(text=line)
            box.label(text=f"residuals: {SHORE_RESIDUALS!r} (blue below, red above)")
        col.separator()
        col.prop(s, "ior_source", expand=True)
        if s.ior_source == "VALUE":
            col.prop(s, "ior")
        elif s.ior_source == "WATER":
            col.prop(s, "salinity")
            col.prop(s, "temperature")
            col.prop(s, "wavelength")
            col.label(text=f"n = {s.ior:.4f}")
        else:
            col.prop(s, "preset")
            col.label(text=f"n = {s.ior:.4f}")


class BATHYWARP_PT_correction(_Panel, bpy.types.Panel):
    bl_label = "Correction"
    bl_idname = "BATHYWARP_PT_correction"

    def draw(self, context):
        s = context.scene.bathywarp
        col = self.layout.column()
        col.prop(s, "mode")
        sub = col.column()
        sub.enabled = s.mode != "direct"
        sub.prop(s, "iterations")
        sub.prop(s, "step")
        sub.prop(s, "relaxation")
        sub.prop(s, "tolerance")
        sub.prop(s, "dsm_source")
        if s.dsm_source == "external":
            sub.prop(s, "resume_with")
        col.prop(s, "water_source", expand=True)
        if s.water_source == "fit" and not s.water_fit:
            col.label(text="no shoreline fit yet (Water panel: Fit From Shoreline)")
        col.prop(s, "reorient")
        if s.reorient != "none":
            col.prop(s, "reorient_positions")
        col.prop(s, "out_dir")
        col.prop(s, "reference_path")
        col.prop(s, "scheduler")
        _draw_job(col, s, "correction", "status", (("bathywarp.run_correction", "PLAY"),
                                                   ("bathywarp.load_run", "FILE_FOLDER")))


class BATHYWARP_UL_iterations(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_property, index=0):
        row = layout.row()
        row.label(text=f"{item.iteration}")
        row.label(text="-" if item.iteration == 0 else f"{item.mean_abs_change:.3f} m")
        row.label(text=f"{100 * item.valid_share:.0f}%")
        row.label(text="" if item.rmse < 0 else f"RMSE {item.rmse:.3f}")


class BATHYWARP_PT_iterations(_Panel, bpy.types.Panel):
    bl_label = "Iterations"
    bl_idname = "BATHYWARP_PT_iterations"

    def draw(self, context):
        s = context.scene.bathywarp
        col = self.layout.column()
        if not s.iterations_done:
            col.label(text="run or load a correction")
            return
        row = col.row()
        for text in ("iter", "mean |change|", "cover", "vs reference"):
            row.label(text=text)
        col.template_list("BATHYWARP_UL_iterations", "", s, "iterations_done", s, "iteration_index", rows=4)
        col.prop(s, "shown_iteration", slider=True)
        col.prop(s, "colour_mode", expand=True)


class BATHYWARP_PT_sections(_Panel, bpy.types.Panel):
    bl_label = "Cross Sections"
    bl_idname = "BATHYWARP_PT_sections"

    def draw(self, context):
        s = context.scene.bathywarp
        col = self.layout.column()
        col.prop(s, "section_object")
        col.prop(s, "exaggeration")
        col.prop(s, "section_spacing")
        col.prop(s, "section_png")
        col.operator("bathywarp.cross_section", icon="IPO_LINEAR")


class BATHYWARP_PT_accuracy(_Panel, bpy.types.Panel):
    bl_label = "Accuracy"
    bl_idname = "BATHYWARP_PT_accuracy"

    def draw(self, context):
        import json

        s = context.scene.bathywarp
        col = self.layout.column()
        col.prop(s, "checkpoints_path")
        col.operator("bathywarp.import_checkpoints", icon="EMPTY_AXIS")
        col.prop(s, "cf_trials")
        col.prop(s, "cf_train_fraction")
        col.operator("bathywarp.calibrate_cf", icon="LINENUMBERS_ON")
        if s.cf_result:
            res = json.loads(s.cf_result)
            box = col.box()
            box.label(text=f"c = {res['c']:.4f} ({res['seabed']} in water, {res['land']} on land)")
            for m, name in (("1", "c = 1"), ("2", "c = 1.34"), ("3", "fitted")):
                r = res["methods"][m]
                box.label(text=f"{name:>9}: RMSE {r['rmse_mean']:.3f} ± {r['rmse_std']:.3f} m, ME {r['me_mean']:+.3f} m")
            col.operator("bathywarp.apply_cf", icon="MOD_DISPLACE")
        col.prop(s, "report_path")
        col.operator("bathywarp.accuracy_report", icon="TEXT")


class BATHYWARP_PT_export(_Panel, bpy.types.Panel):
    bl_label = "Export"
    bl_idname = "BATHYWARP_PT_export"

    def draw(self, context):
        s = context.scene.bathywarp
        col = self.layout.column()
        col.prop(s, "export_dir")
        col.operator("bathywarp.export", icon="EXPORT")


CLASSES = (BATHYWARP_PT_block, BATHYWARP_PT_dsm, BATHYWARP_PT_water, BATHYWARP_PT_correction,
           BATHYWARP_UL_iterations, BATHYWARP_PT_iterations, BATHYWARP_PT_sections, BATHYWARP_PT_accuracy,
           BATHYWARP_PT_export)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
