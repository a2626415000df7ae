# adit_api: the transport-free facade (see README.md). Nothing here yet beyond the target.
