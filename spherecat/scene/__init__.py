"""Scene descriptions: the chessboard, pose generation and scene files."""
