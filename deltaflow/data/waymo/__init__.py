"""Waymo Open Dataset v1.4 (scene-flow release) without TensorFlow: TFRecords, Frame messages, range images.

``proto`` (our classes of the schema subset), ``tfrecord`` (framing and CRCs), ``range_image``
(geometry), ``frame`` (one record → points and labels), ``v2`` (the Parquet layout), ``convert``
(one segment → HDF5), ``preprocess`` (a folder of segments). See docs/waymo.md.
"""
