"""The numpy half of the YOLOv8 detector: letterbox, head decoding and NMS, on hand-made outputs."""

import numpy as np
import pytest

from dualtwin.errors import ConfigError
from dualtwin.perception.yolo import LETTERBOX_FILL, Letterbox, box_iou, decode_yolov8, letterbox_image, nms
from fakes.yolo_onnx import yolo_output

D415 = Letterbox.fit(640, 480, 320)


def test_the_d415_frame_is_halved_and_padded_40_px_above_and_below():
    assert (D415.scale, D415.pad_x_px, D415.pad_y_px, D415.resized_size_px) == (0.5, 0, 40, (320, 240))
    rgb = np.full((480, 640, 3), 200, np.uint8)
    rgb[0:2, 0:2] = (255, 0, 0)  # the top-left 2×2 red block averages into input pixel (0, 40)
    tensor, fit = letterbox_image(rgb, 320)
    assert fit == D415
    assert tensor.shape == (1, 3, 320, 320) and tensor.dtype == np.float32
    assert np.all(tensor[0, :, :40] == np.float32(LETTERBOX_FILL / 255))
    assert np.all(tensor[0, :, 280:] == np.float32(LETTERBOX_FILL / 255))
    assert np.all(tensor[0, :, 41:280] == np.float32(200 / 255))
    assert tensor[0, :, 40, 0].tolist() == pytest.approx([1.0, 0.0, 0.0])  # channels stay R, G, B


def test_letterbox_of_odd_sizes_follows_ultralytics_rounding():
    fit = Letterbox.fit(500, 333, 320)  # r = 0.64: 320×213, 107 px of padding, 53 above
    assert (fit.resized_size_px, fit.pad_x_px, fit.pad_y_px) == ((320, 213), 0, 53)
    tall = Letterbox.fit(240, 480, 320)  # r = 2/3: 160×320, 80 px either side
    assert (tall.resized_size_px, tall.pad_x_px, tall.pad_y_px) == ((160, 320), 80, 0)
    assert tall.to_image(np.array([80.0, 0.0, 240.0, 320.0])).tolist() == [0.0, 0.0, 240.0, 480.0]


def test_boxes_are_mapped_back_to_image_pixels_and_clipped():
    boxes = D415.to_image(np.array([[10.0, 50.0, 30.0, 70.0], [-5.0, 20.0, 330.0, 300.0]]))
    assert boxes.tolist() == [[20.0, 20.0, 60.0, 60.0], [0.0, 0.0, 640.0, 480.0]]


def test_nms_keeps_the_best_of_overlapping_boxes_best_first():
    boxes = np.array(
        [
            [0, 0, 10, 10],  # 0: 0.8
            [1, 0, 11, 10],  # 1: 0.9, IoU with 0 = 90/110 = 0.818
            [20, 20, 30, 30],  # 2: 0.7, alone
            [0, 5, 10, 15],  # 3: 0.6, IoU with 1 = 45/155 = 0.29
        ],
        float,
    )
    scores = np.array([0.8, 0.9, 0.7, 0.6])
    assert nms(boxes, scores, 0.5).tolist() == [1, 2, 3]
    assert nms(boxes, scores, 0.2).tolist() == [1, 2]
    assert nms(boxes, scores, 0.9).tolist() == [1, 0, 2, 3]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_nms_breaks_ties_by_index_and_boxes_of_zero_area_never_overlap():
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [5, 5, 5, 5]], float)
    assert nms(boxes, np.array([0.5, 0.5, 0.5]), 0.5).tolist() == [0, 2]
    assert box_iou(boxes[0], boxes).tolist() == [1.0, 1.0, 0.0]


def test_nms_rejects_mismatched_inputs():
    with pytest.raises(ConfigError, match="2 boxes but 1 scores"):
        nms(np.zeros((2, 4)), np.zeros(1), 0.5)
    with pytest.raises(ConfigError, match="iou_threshold"):
        nms(np.zeros((1, 4)), np.zeros(1), 1.5)


def test_decode_gives_exact_boxes_in_camera_pixels():
    # cx, cy, w, h in the 320 px input; the D415 frame is input·2 with y shifted by the 40 px pad.
    output = yolo_output(
        [(100, 120, 40, 20), (200, 160, 30, 60), (50, 250, 10, 10)],
        [2, 0, 5],
        [0.95, 0.5, 0.1],
        num_classes=6,
    )
    found = decode_yolov8(output, conf_threshold=0.25, iou_threshold=0.7, letterbox=D415)
    assert [(d.class_id, d.confidence) for d in found] == [(2, pytest.approx(0.95)), (0, pytest.approx(0.5))]
    assert found[0].box_xyxy_px.tolist() == [160.0, 140.0, 240.0, 180.0]
    assert found[1].box_xyxy_px.tolist() == [370.0, 180.0, 430.0, 300.0]
    low = decode_yolov8(output, conf_threshold=0.1, iou_threshold=0.7, letterbox=D415)
    assert low[-1].class_id == 5 and low[-1].box_xyxy_px.tolist() == [90.0, 410.0, 110.0, 430.0]


def test_each_anchor_takes_its_best_class():
    output = yolo_output([(100, 100, 20, 20)], [1], [0.6], num_classes=3)
    output[0, 4 + 2, 0] = 0.8  # the same anchor scores class 2 higher
    (only,) = decode_yolov8(output, conf_threshold=0.5, iou_threshold=0.5, letterbox=D415)
    assert (only.class_id, only.confidence) == (2, pytest.approx(0.8))


def test_nms_is_class_wise_unless_agnostic():
    same_place = [(100, 100, 40, 40), (102, 100, 40, 40), (101, 100, 40, 40)]
    output = yolo_output(same_place, [0, 0, 3], [0.9, 0.8, 0.7], num_classes=6)
    classwise = decode_yolov8(output, conf_threshold=0.25, iou_threshold=0.5, letterbox=D415)
    assert [(d.class_id, round(d.confidence, 2)) for d in classwise] == [(0, 0.9), (3, 0.7)]
    agnostic = decode_yolov8(output, conf_threshold=0.25, iou_threshold=0.5, letterbox=D415, agnostic=True)
    assert [(d.class_id, round(d.confidence, 2)) for d in agnostic] == [(0, 0.9)]
    assert classwise[1].box_xyxy_px.tolist() == [162.0, 80.0, 242.0, 160.0]


def test_decode_keeps_at_most_max_detections():
    boxes = [(10 + 12 * k, 100, 10, 10) for k in range(20)]
    output = yolo_output(boxes, [0] * 20, [0.5 + k / 100 for k in range(20)], num_classes=1)
    found = decode_yolov8(output, conf_threshold=0.25, iou_threshold=0.5, letterbox=D415, max_detections=3)
    assert [round(d.confidence, 2) for d in found] == [0.69, 0.68, 0.67]


def test_decode_rejects_an_output_that_is_not_a_yolov8_head():
    with pytest.raises(ConfigError, match=r"\(1, 4 \+ classes, anchors\)"):
        decode_yolov8(np.zeros((1, 4, 2100)), conf_threshold=0.5, iou_threshold=0.5, letterbox=D415)
