"""Readers and writers: LabelMe 5.2.1, YOLO pseudo four-keypoint, COCO keypoints."""
