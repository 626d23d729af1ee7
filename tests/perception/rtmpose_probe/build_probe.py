"""Build probe.onnx: an ONNX model with RTMPose's interface (COCO-17 body, input (1, 3, 256, 192), outputs
SimCC x (1, 17, 384) and y (1, 17, 512) at split ratio 2) for testing koopgait's RTMPose path through rtmlib
without a trained model. It is no pose model: it finds the brightest spot of the input's channel 2 (red, as
rtmlib hands the model BGR images) and puts each keypoint at that spot plus a fixed offset (TEMPLATE_PX, in
model-input pixels: a person facing the camera, nose at the spot). Run with the onnx package installed:

    python tests/perception/rtmpose_probe/build_probe.py

It writes probe.onnx beside itself, and identity.onnx: a valid ONNX model of another interface (one input, one
output), byte for byte the same each time.
"""

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

WIDTH, HEIGHT, SPLIT = 192, 256, 2
GAIN = 0.3
"""Scale of the normalised red channel: a spot of red 255 (normalised by rtmlib to 2.64) scores 0.79."""
TEMPLATE_PX = np.array([
    [0, 0], [3, -3], [-3, -3], [6, -2], [-6, -2],  # nose, l/r eye, l/r ear
    [10, 10], [-10, 10], [14, 22], [-14, 22], [15, 32], [-15, 32],  # l/r shoulder, elbow, wrist
    [6, 34], [-6, 34], [7, 50], [-7, 50], [7, 66], [-7, 66],  # l/r hip, knee, ankle
], dtype=int)
"""COCO-17 keypoint offsets from the spot, in model-input pixels (x right, y down; the person's left on the
image's right)."""


def shift_kernel(offsets_px: np.ndarray) -> tuple[np.ndarray, int]:
    """Conv weights (17, 1, 2M + 1) moving a SimCC profile's peak by each offset (in SimCC bins), and M."""
    bins = SPLIT * offsets_px
    margin = int(np.abs(bins).max())
    weights = np.zeros((len(bins), 1, 2 * margin + 1), np.float32)
    weights[np.arange(len(bins)), 0, margin - bins] = 1.0
    return weights, margin


def axis_nodes(name: str, reduce_axis: int, offsets_px: np.ndarray) -> tuple[list, list]:
    """Nodes and initialisers from the red channel to one axis's SimCC output `name`."""
    weights, margin = shift_kernel(offsets_px)
    inits = [numpy_helper.from_array(np.array([reduce_axis], np.int64), f"{name}_axis"),
             numpy_helper.from_array(np.array([1.0, 1.0, float(SPLIT)], np.float32), f"{name}_scales"),
             numpy_helper.from_array(weights, f"{name}_shift")]
    nodes = [
        helper.make_node("ReduceMax", ["red", f"{name}_axis"], [f"{name}_profile"], keepdims=0),
        helper.make_node("Mul", [f"{name}_profile", "gain"], [f"{name}_scaled"]),
        helper.make_node("Resize", [f"{name}_scaled", "", f"{name}_scales"], [f"{name}_bins"], mode="linear",
                         coordinate_transformation_mode="asymmetric"),
        helper.make_node("Conv", [f"{name}_bins", f"{name}_shift"], [name], pads=[margin, margin]),
    ]
    return nodes, inits


def build() -> onnx.ModelProto:
    red = [helper.make_node("Slice", ["input", "c_start", "c_end", "c_axis"], ["red"])]  # (1, 1, H, W)
    x_nodes, x_inits = axis_nodes("simcc_x", 2, TEMPLATE_PX[:, 0])  # the max over rows: a profile along x
    y_nodes, y_inits = axis_nodes("simcc_y", 3, TEMPLATE_PX[:, 1])
    inits = [numpy_helper.from_array(np.array([2], np.int64), "c_start"),
             numpy_helper.from_array(np.array([3], np.int64), "c_end"),
             numpy_helper.from_array(np.array([1], np.int64), "c_axis"),
             numpy_helper.from_array(np.array(GAIN, np.float32), "gain")]
    graph = helper.make_graph(
        red + x_nodes + y_nodes, "rtmpose_probe",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, HEIGHT, WIDTH])],
        [helper.make_tensor_value_info("simcc_x", TensorProto.FLOAT, [1, len(TEMPLATE_PX), SPLIT * WIDTH]),
         helper.make_tensor_value_info("simcc_y", TensorProto.FLOAT, [1, len(TEMPLATE_PX), SPLIT * HEIGHT])],
        inits + x_inits + y_inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], producer_name="koopgait tests")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


def identity() -> onnx.ModelProto:
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "identity",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 8, 8])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], producer_name="koopgait tests")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


if __name__ == "__main__":
    for name, model in (("probe.onnx", build()), ("identity.onnx", identity())):
        out = Path(__file__).with_name(name)
        out.write_bytes(model.SerializeToString())
        print(f"wrote {out}")
