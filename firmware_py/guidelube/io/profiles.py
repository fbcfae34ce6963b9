"""The device profiles as the I/O side names them: re-exported from `guidelube.profiles`,
the package that owns them (below both config and io, so the two import no cycle)."""

from guidelube.profiles import (
    MAX_PROFILE_BYTES,
    PROFILE_FORMAT,
    PROFILE_VERSIONS,
    ChannelGroup,
    ChannelStatus,
    DataType,
    DeviceProfile,
    Function,
    Kind,
    ProfileError,
    RangeRegister,
    RawRange,
    RegisterWrite,
    ResolvedChannel,
    ResolvedRangeCheck,
    ResolvedStatus,
    StatusCode,
    WatchdogSpec,
    WordOrder,
    available_profiles,
    check_site_dir,
    load_profile,
    parse_profile,
    parse_profile_file,
    profile_dir,
    site_profile_ids,
)

__all__ = [
    "MAX_PROFILE_BYTES", "PROFILE_FORMAT", "PROFILE_VERSIONS", "ChannelGroup", "ChannelStatus",
    "DataType", "DeviceProfile", "Function", "Kind", "ProfileError", "RangeRegister",
    "RawRange", "RegisterWrite", "ResolvedChannel", "ResolvedRangeCheck", "ResolvedStatus", "StatusCode", "WatchdogSpec",
    "WordOrder", "available_profiles", "check_site_dir", "load_profile", "parse_profile",
    "parse_profile_file", "profile_dir", "site_profile_ids",
]
