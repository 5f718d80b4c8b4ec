"""The two sides of the link: OperatorSide (loop 1 and the operator's end of loop 2) and RemoteSide."""
