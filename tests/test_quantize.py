"""occnet.deploy.export.quantize_int8's options: the format, the weight scales and the range method each
reach the graph onnxruntime writes; unknown ones are refused by name."""
import io
import warnings

import numpy as np
import pytest

from labelgen.common.errors import ConfigError


def _blob() -> bytes:
    """A two-conv float32 ONNX model (B, 1, 12, 8) -> (B, 3, 12, 8) probabilities, as occ export writes."""
    import torch
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 3, padding=1), torch.nn.ReLU(), torch.nn.Conv2d(4, 3, 3, padding=1),
                              torch.nn.Softmax(1)).eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.zeros(2, 1, 12, 8),), buf, dynamo=False, opset_version=17, input_names=["input"],
                          output_names=["probs"], dynamic_axes={"input": {0: "batch"}, "probs": {0: "batch"}})
    return buf.getvalue()


def _calibration() -> np.ndarray:
    return (np.random.default_rng(0).random((16, 12, 8)) < 0.2).astype(np.uint8)


def _graph(blob):
    import onnx
    return onnx.load_from_string(blob).graph


@pytest.mark.parametrize("method", ["minmax", "entropy", "percentile"])
def test_formats_and_scales_reach_the_graph(method):
    from occnet.deploy.export import quantize_int8
    blob, x = _blob(), _calibration()
    for fmt, conv_op in (("qdq", "Conv"), ("qoperator", "QLinearConv")):
        for per_channel in (True, False):
            g = _graph(quantize_int8(blob, x, quant_format=fmt, per_channel=per_channel, calibration_method=method))
            ops = [n.op_type for n in g.node]
            assert ops.count(conv_op) == 2, (fmt, ops)
            if fmt == "qoperator":
                assert "Conv" not in ops
                continue
            # QDQ: each conv weight is an int8 initializer dequantised by a scale per output channel or one scale
            inits = {i.name: i for i in g.initializer}
            deq = [n for n in g.node if n.op_type == "DequantizeLinear" and n.input[0] in inits
                   and inits[n.input[0]].data_type == 3]  # 3: INT8
            assert sorted(list(inits[n.input[1]].dims) for n in deq) == ([[3], [4]] if per_channel else [[], []])



def test_the_range_method_sets_the_activation_scales():
    # the calibration method is not only accepted but used: percentile clips the activations' range that minmax
    # takes whole, so their QuantizeLinear scales differ (entropy equals minmax on data this small)
    from occnet.deploy.export import quantize_int8
    blob, x = _blob(), _calibration()

    def act_scales(method):
        g = _graph(quantize_int8(blob, x, quant_format="qdq", per_channel=False, calibration_method=method))
        inits = {i.name: i for i in g.initializer}
        from onnx import numpy_helper
        return [float(numpy_helper.to_array(inits[n.input[1]])) for n in g.node if n.op_type == "QuantizeLinear"]
    mm, pc = act_scales("minmax"), act_scales("percentile")
    assert len(mm) == len(pc) > 0 and mm != pc

def test_unknown_options_are_refused_by_name():
    from occnet.deploy.export import quantize_int8
    blob, x = _blob(), _calibration()
    with pytest.raises(ConfigError, match="^quant_format 'qlinear'"):
        quantize_int8(blob, x, quant_format="qlinear")
    with pytest.raises(ConfigError, match="^calibration_method 'kl'"):
        quantize_int8(blob, x, calibration_method="kl")
