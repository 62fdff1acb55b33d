//! Matching a trajectory's time stamps to a sequence's frames.

use super::FusionError;

/// For every frame time, the index of the pose whose time stamp is nearest, if it is within
/// `tolerance_s`. Pose times need not be sorted; ties go to the earlier pose in the list.
pub fn match_poses_to_frames(
    frame_times_s: &[f64],
    pose_times_s: &[f64],
    tolerance_s: f64,
) -> Vec<Option<usize>> {
    let mut order: Vec<usize> = (0..pose_times_s.len())
        .filter(|&i| pose_times_s[i].is_finite())
        .collect();
    order.sort_by(|&a, &b| pose_times_s[a].total_cmp(&pose_times_s[b]).then(a.cmp(&b)));
    frame_times_s
        .iter()
        .map(|&t| {
            if !t.is_finite() {
                return None;
            }
            let at = order.partition_point(|&i| pose_times_s[i] < t);
            let mut best: Option<(f64, usize)> = None;
            for &i in order[at.saturating_sub(1)..(at + 1).min(order.len())].iter() {
                let d = (pose_times_s[i] - t).abs();
                if d <= tolerance_s && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, i));
                }
            }
            best.map(|(_, i)| i)
        })
        .collect()
}

/// Like [`match_poses_to_frames`], but every frame must have a pose: the first frame without
/// one is reported (typically a trajectory shorter than the sequence).
pub fn require_pose_for_every_frame(
    frame_times_s: &[f64],
    pose_times_s: &[f64],
    tolerance_s: f64,
) -> Result<Vec<usize>, FusionError> {
    let matched = match_poses_to_frames(frame_times_s, pose_times_s, tolerance_s);
    let mut out = Vec::with_capacity(matched.len());
    for (frame, m) in matched.into_iter().enumerate() {
        match m {
            Some(i) => out.push(i),
            None => {
                let finite = pose_times_s.iter().copied().filter(|t| t.is_finite());
                let first = finite.clone().fold(f64::INFINITY, f64::min);
                let last = finite.fold(f64::NEG_INFINITY, f64::max);
                return Err(FusionError::MissingPose {
                    frame,
                    timestamp_s: frame_times_s[frame],
                    tolerance_s,
                    poses: pose_times_s.len(),
                    first_pose_s: first,
                    last_pose_s: last,
                });
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_within_tolerance() {
        let frames = [0.0, 0.1, 0.2, 0.3];
        let poses = [0.21, 0.0, 0.099, 0.5];
        assert_eq!(
            match_poses_to_frames(&frames, &poses, 0.02),
            vec![Some(1), Some(2), Some(0), None]
        );
    }

    #[test]
    fn short_trajectory_is_an_error() {
        let frames: Vec<f64> = (0..10).map(|i| i as f64 / 30.0).collect();
        let poses: Vec<f64> = frames[..6].to_vec();
        let err = require_pose_for_every_frame(&frames, &poses, 0.01).unwrap_err();
        match &err {
            FusionError::MissingPose { frame, poses, .. } => {
                assert_eq!((*frame, *poses), (6, 6));
            }
            other => panic!("unexpected {other:?}"),
        }
        assert!(err.to_string().contains("frame 6"), "{err}");
        assert_eq!(
            require_pose_for_every_frame(&frames, &frames, 0.01).expect("complete"),
            (0..10).collect::<Vec<_>>()
        );
    }
}
