"""Services that run a loaded model over data: ``FlowStream`` (stream.py: scans pushed one at a time,
poses given or from KISS-ICP odometry) and ``predict_logs`` (sequence.py: resumable FLOWS.h5 of every
sweep of a folder of preprocessed logs). Scoring predictions is ``deltaflow.metrics``; loading a model is
``deltaflow.load`` (``deltaflow.models``)."""
