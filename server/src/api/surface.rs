//! The whole request surface without a server: any bytes as any method's request message,
//! through the decoding and every check its handler makes before it reads the store. The
//! fuzz target `request_surface` drives it; a request must come out accepted or refused
//! with a caller's status (never a panic, never INTERNAL) whose message stays short.
use ciql_proto::v1 as pb;
use tonic::{Code, Status};

use super::convert;
use crate::bounds::{policies as pol, video as vid};
use crate::demos::dataset::{self, Limits};
use crate::error::{Error, Result};
use crate::sim::registry;

/// Every method, by its full name, in the order [`check`] takes them.
pub const METHODS: [&str; 34] = [
    "Datasets/Upload",
    "Datasets/List",
    "Datasets/Get",
    "Datasets/Delete",
    "Datasets/Score",
    "Datasets/Combine",
    "Datasets/Generate",
    "Datasets/Render",
    "Jobs/Create",
    "Jobs/Get",
    "Jobs/List",
    "Jobs/Watch",
    "Jobs/Cancel",
    "Jobs/Hold",
    "Jobs/Release",
    "Policies/List",
    "Policies/Get",
    "Policies/Act",
    "Policies/Control",
    "Policies/RecoverReward",
    "Policies/Evaluate",
    "Policies/Render",
    "Sweeps/Create",
    "Sweeps/Get",
    "Sweeps/List",
    "Sweeps/Watch",
    "Sweeps/Cancel",
    "Sweeps/Hold",
    "Sweeps/Release",
    "Sweeps/Report",
    "System/GetInfo",
    "Envs/List",
    "Envs/Get",
    "Policies/Export",
];

/// The codes a refused request may answer with.
pub const CALLER_CODES: [Code; 4] =
    [Code::InvalidArgument, Code::ResourceExhausted, Code::FailedPrecondition, Code::NotFound];

/// Decodes `bytes` as the request of `METHODS[method % len]` and runs its handler's
/// store-free checks, with a Lift policy (50 numbers an observation, 7 an action) where the
/// check needs the policy's sizes. Returns the status a server would answer.
pub fn check(method: usize, bytes: &[u8]) -> std::result::Result<(), Status> {
    let name = METHODS[method % METHODS.len()];
    checked(name, bytes).map_err(Status::from)
}

fn decode<M: prost::Message + Default>(bytes: &[u8]) -> Result<M> {
    M::decode(bytes).map_err(|e| {
        Error::invalid(
            "body",
            format!(
                "not a valid protobuf message of this method's type ({})",
                crate::error::quote(&e.to_string())
            ),
        )
    })
}

/// A request with nothing to check beyond its decoding.
fn decoded<M: prost::Message + Default>(bytes: &[u8]) -> Result<()> {
    decode::<M>(bytes).map(|_| ())
}

fn checked(name: &str, bytes: &[u8]) -> Result<()> {
    let spec = registry::spec("iiwa-lift-v1")?;
    let (o, a) = (spec.observation_size, spec.action_size);
    match name {
        "Datasets/Upload" => match decode::<pb::UploadRequest>(bytes)?.item {
            Some(pb::upload_request::Item::Header(h)) => {
                convert::upload_header(&h)?;
            }
            Some(pb::upload_request::Item::Trajectory(t)) => {
                let structured = convert::structured(t);
                dataset::from_structured(0, structured, &spec, &Limits::default())?;
            }
            Some(pb::upload_request::Item::Chunk(_)) | None => {}
        },
        "Datasets/Score" => {
            let r = decode::<pb::ScoreRequest>(bytes)?;
            convert::confidence_from_pb(r.params.as_ref(), "params")?;
        }
        "Datasets/Combine" => convert::combine_request(&decode(bytes)?)?,
        "Datasets/Generate" => {
            convert::generate_request(&decode(bytes)?)?;
        }
        "Datasets/Render" => {
            let r = decode::<pb::RenderDatasetRequest>(bytes)?;
            super::video::positions(&r.trajectories, 30)?;
            super::video::cameras(r.video.as_ref())?;
        }
        "Jobs/Create" => {
            convert::job_request(&decode(bytes)?)?;
        }
        "Jobs/List" => {
            convert::job_filter(&decode(bytes)?)?;
        }
        "Jobs/Watch" => {
            if decode::<pb::WatchJobRequest>(bytes)?.after_seq < 0 {
                return Err(Error::invalid("after_seq", "must not be negative"));
            }
        }
        "Policies/Act" => {
            convert::act_rows(&decode::<pb::ActRequest>(bytes)?.observations, o)?;
        }
        "Policies/Control" => match decode::<pb::ControlRequest>(bytes)?.item {
            Some(pb::control_request::Item::Observation(ob)) => {
                convert::control_observation(&ob, o)?;
            }
            Some(pb::control_request::Item::Open(_)) | None => {}
        },
        "Policies/RecoverReward" => {
            if let Some(pb::recover_reward_request::Input::Transitions(t)) =
                decode::<pb::RecoverRewardRequest>(bytes)?.input
            {
                super::policies::check_transitions(&t, o, a)?;
            }
        }
        "Policies/Evaluate" => {
            let r = decode::<pb::EvaluateRequest>(bytes)?;
            let numbers = (r.episodes, r.horizon, r.seed);
            convert::rollout_numbers(numbers, 10, pol::EVAL_EPISODES, pol::EVAL_HORIZON)?;
        }
        "Policies/Render" => {
            let r = decode::<pb::RenderPolicyRequest>(bytes)?;
            let numbers = (r.episodes, r.horizon, r.seed);
            convert::rollout_numbers(numbers, 1, vid::EPISODES, vid::HORIZON)?;
            super::video::cameras(r.video.as_ref())?;
        }
        "Sweeps/Create" => {
            convert::sweep_request(&decode(bytes)?)?;
        }
        "Sweeps/Report" => {
            crate::bounds::sweeps::REPORT_SWEEPS
                .check(decode::<pb::ReportSweepsRequest>(bytes)?.ids.len())?;
        }
        // Requests of ids only: any id is looked up (NOT_FOUND when absent).
        "Datasets/Get" => decoded::<pb::GetDatasetRequest>(bytes)?,
        "Datasets/Delete" => decoded::<pb::DeleteDatasetRequest>(bytes)?,
        "Datasets/List" => decoded::<pb::ListDatasetsRequest>(bytes)?,
        "Jobs/Get" => decoded::<pb::GetJobRequest>(bytes)?,
        "Jobs/Cancel" => decoded::<pb::CancelJobRequest>(bytes)?,
        "Jobs/Hold" => decoded::<pb::HoldJobRequest>(bytes)?,
        "Jobs/Release" => decoded::<pb::ReleaseJobRequest>(bytes)?,
        "Policies/List" => decoded::<pb::ListPoliciesRequest>(bytes)?,
        "Policies/Get" => decoded::<pb::GetPolicyRequest>(bytes)?,
        "Sweeps/List" => decoded::<pb::ListSweepsRequest>(bytes)?,
        "Sweeps/Get" | "Sweeps/Watch" | "Sweeps/Cancel" | "Sweeps/Hold" | "Sweeps/Release" => {
            decoded::<pb::GetSweepRequest>(bytes)?
        }
        "System/GetInfo" => decoded::<pb::GetInfoRequest>(bytes)?,
        "Envs/List" => decoded::<pb::ListEnvsRequest>(bytes)?,
        "Policies/Export" => {
            super::policies::export_format(&decode::<pb::ExportPolicyRequest>(bytes)?.format)?;
        }
        "Envs/Get" => {
            convert::known_env(&decode::<pb::GetEnvRequest>(bytes)?.id)?;
        }
        other => unreachable!("{other} is in METHODS"),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every method of the proto has its entry (a method added to the proto without one
    /// fails here), and hostile inputs come out as a caller's status with a short message.
    #[test]
    fn every_method_is_checked_and_hostile_bytes_are_refused_cleanly() {
        use prost::Message as _;
        let set =
            prost_types::FileDescriptorSet::decode(ciql_proto::v1::FILE_DESCRIPTOR_SET).unwrap();
        let mut methods: Vec<String> = set
            .file
            .iter()
            .flat_map(|f| {
                f.service.iter().flat_map(|s| {
                    s.method.iter().map(move |m| format!("{}/{}", s.name(), m.name()))
                })
            })
            .collect();
        methods.sort();
        let mut ours: Vec<String> = METHODS.iter().map(|m| (*m).to_owned()).collect();
        ours.sort();
        assert_eq!(methods, ours);
        let huge_name = pb::CreateJobRequest {
            algorithm: "ciql-a".into(),
            name: "\u{202e}".repeat(10_000),
            ..Default::default()
        };
        let wide_seed = pb::CreateJobRequest {
            algorithm: "ciql-a".into(),
            seeds: vec![1 << 63],
            dataset_ids: vec![1],
            ..Default::default()
        };
        let many_ids = pb::CreateJobRequest {
            algorithm: "ciql-a".into(),
            dataset_ids: (1..100_000).collect(),
            ..Default::default()
        };
        let twice = pb::CreateSweepRequest {
            name: "s".into(),
            algorithms: vec!["ciql-a".into()],
            dataset_ids: vec![1],
            seeds: vec![0, 0],
            ..Default::default()
        };
        for (method, bytes, code, field) in [
            (8, huge_name.encode_to_vec(), Code::InvalidArgument, "name"),
            (8, wide_seed.encode_to_vec(), Code::InvalidArgument, "seeds[0]"),
            (8, many_ids.encode_to_vec(), Code::InvalidArgument, "dataset_ids"),
            (22, twice.encode_to_vec(), Code::InvalidArgument, "seeds[1]"),
            (17, vec![0xff, 0xff, 0xff], Code::InvalidArgument, "body"),
        ] {
            let s = check(method, &bytes).unwrap_err();
            assert_eq!(s.code(), code, "{}: {}", METHODS[method], s.message());
            assert!(s.message().starts_with(&format!("{field}:")), "{}", s.message());
            assert!(s.message().len() < 2100, "{}", s.message().len());
        }
        assert!(
            check(2, &pb::GetDatasetRequest { id: 7, ..Default::default() }.encode_to_vec())
                .is_ok()
        );
    }
}
