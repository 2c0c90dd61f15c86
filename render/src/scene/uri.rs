//! Confines a glTF file's external references to the scene's own folder.
//!
//! The `gltf` crate resolves `../x.bin` or `/etc/passwd` without question;
//! a dataset tool that loads scenes from the internet must not.

use std::path::{Component, Path, PathBuf};

/// Where a glTF URI points, once checked.
#[derive(Debug, PartialEq)]
pub enum Resolved {
    /// `data:` URI: the payload is inline.
    Data,
    /// A file inside the scene's folder.
    File(PathBuf),
}

/// Checks `uri` (as written in the glTF) against the folder `base`.
/// Returns a human-readable reason on refusal.
pub fn resolve(base: &Path, uri: &str) -> Result<Resolved, String> {
    if uri.starts_with("data:") {
        return Ok(Resolved::Data);
    }
    let path_part = if let Some(rest) = uri.strip_prefix("file://") {
        rest
    } else if let Some(rest) = uri.strip_prefix("file:") {
        rest
    } else if let Some(colon) = uri.find(':') {
        let scheme = &uri[..colon];
        // A one-letter "scheme" is a Windows drive letter: an absolute path.
        return Err(if scheme.len() == 1 {
            format!(
                "URI {uri:?} is an absolute path; only paths inside the scene's folder are allowed"
            )
        } else {
            format!("URI {uri:?} uses the scheme {scheme:?}; only data: URIs and relative file paths are allowed")
        });
    } else {
        uri
    };
    let decoded = urlencoding::decode(path_part)
        .map_err(|_| format!("URI {uri:?} is not valid percent-encoded UTF-8"))?;
    let rel = Path::new(decoded.as_ref());
    if decoded.starts_with('/') || decoded.starts_with('\\') || rel.is_absolute() {
        return Err(format!(
            "URI {uri:?} is an absolute path; only paths inside the scene's folder are allowed"
        ));
    }
    for comp in rel.components() {
        match comp {
            Component::Normal(_) | Component::CurDir => {}
            _ => {
                return Err(format!(
                    "URI {uri:?} leaves the scene's folder (`..` is not allowed)"
                ))
            }
        }
    }
    if decoded.contains('\\') {
        return Err(format!("URI {uri:?} contains a backslash; use '/'"));
    }
    let full = base.join(rel);
    // Symlinks could still point outside: compare canonical paths.
    let canon_base = base
        .canonicalize()
        .map_err(|e| format!("scene folder {}: {e}", base.display()))?;
    let canon = full
        .canonicalize()
        .map_err(|e| format!("URI {uri:?}: file {} cannot be opened: {e}", full.display()))?;
    if !canon.starts_with(&canon_base) {
        return Err(format!(
            "URI {uri:?} resolves to {}, outside the scene's folder",
            canon.display()
        ));
    }
    Ok(Resolved::File(canon))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_data_and_inside_files_refuses_escapes() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        std::fs::write(dir.path().join("sub/a b.bin"), b"x").unwrap();
        std::fs::write(dir.path().join("top.bin"), b"x").unwrap();
        let base = dir.path().join("sub");
        assert_eq!(
            resolve(&base, "data:application/octet-stream;base64,AA=="),
            Ok(Resolved::Data)
        );
        assert!(matches!(resolve(&base, "a%20b.bin"), Ok(Resolved::File(_))));
        assert!(matches!(
            resolve(&base, "./a%20b.bin"),
            Ok(Resolved::File(_))
        ));
        for bad in [
            "../top.bin",
            "sub/../../top.bin",
            "%2E%2E/top.bin",
            "/etc/passwd",
            "file:///etc/passwd",
            "http://example.com/a.bin",
            "C:/Windows/a.bin",
            "missing.bin",
        ] {
            assert!(resolve(&base, bad).is_err(), "{bad} was accepted");
        }
    }

    #[cfg(unix)]
    #[test]
    fn refuses_symlink_out_of_folder() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("scene")).unwrap();
        std::fs::write(dir.path().join("secret.bin"), b"x").unwrap();
        std::os::unix::fs::symlink(
            dir.path().join("secret.bin"),
            dir.path().join("scene/link.bin"),
        )
        .unwrap();
        let err = resolve(&dir.path().join("scene"), "link.bin").unwrap_err();
        assert!(err.contains("outside"), "{err}");
    }
}
