# adit_proto: adit/v1/*.proto and the generated messages and gRPC stubs (see README.md).
