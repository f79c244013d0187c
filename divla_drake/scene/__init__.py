"""Scene geometry shared by every task: shapes, solids, cameras."""
