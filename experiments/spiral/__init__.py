"""The irregular-spiral regression of the DP-AG paper (Section 6.1): the paper's protocol and an earlier one."""
