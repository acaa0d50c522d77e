"""Sessions on disk: the MCAP recorder and its topics and schemas, reading sessions back, and
ROS 2 bags.

May import: ``fieldnav.core`` (and the pipeline settings for type checking only: a recorder
stores them, it does not build estimators).
"""
