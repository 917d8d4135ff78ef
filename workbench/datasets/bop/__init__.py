"""The BOP format (thodan/bop_toolkit, docs/bop_datasets_format.md), split as the toolkit splits it:
`inout` reads and writes its files (one pair per format, as the toolkit's inout.py), `results` the
results CSV, `dataset` reads a scene as a workbench Dataset (`BopDataset`), `export` writes any
project Dataset as a BOP dataset (`write_bop_dataset`).

Layout: ROOT/camera.json; ROOT/models/{models_info.json, obj_XXXXXX.ply}; optional ROOT/models_eval/
(the point sets pose errors are computed on); optional ROOT/classes.txt (this project's extension:
line i names obj_id i, so YCB-Video names survive a round trip); per scene
ROOT/<split>/<scene:06d>/{scene_camera,scene_gt,scene_gt_info}.json, rgb/ (.png or .jpg), depth/,
mask_visib/<im_id:06d>_<gt_idx:06d>.png.

Units: BOP is millimetres (translations, model vertices, diameters; depth x depth_scale = mm). Every
function converts at the edge, so the records it takes and returns are in metres.

Boxes: the toolkit's (x, y, w, h) has w = x_max - x_min over the pixels (misc.calc_2d_bbox), so the
workbench's pixel-edge box (x1, y1, x2, y2) is (x, y, x + w + 1, y + h + 1).

A dataset's own models go with its own poses: BOP's ycbv models sit in other frames than the original
YCB-Video models (a per-object offset, cosypose's make_ycbv_compat_models.py), so nothing here mixes
them; the by-name symmetries of workbench.core.objects are used only where models_info.json carries no
symmetries at all.
"""
